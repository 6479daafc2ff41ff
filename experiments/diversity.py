"""How differently the trained members err: are the families distinct, or copies?

    python -m experiments.diversity [--root artifacts] [--split val] [--variant deterministic]

Over the split's targets, for every trained member of the learned families found under
``<root>/members/<family>/<variant>/seed=<s>/proposals/<split>.npz``:

- the Pearson correlation of per-agent minADE_5 between two members (each ranked by its
  own probabilities, as the devkit ranks), mean over pairs of one family (other seeds)
  against mean over pairs of two families;
- the symmetric chamfer ADE between two members' top-10 mode sets (for every mode of one
  set the ADE to the nearest mode of the other, averaged both ways), mean over agents,
  within against across families;
- which family is best on average (lowest mean minADE_5, per agent averaged over the
  family's seeds), and the share of agents on which another family is best.

Ensembles gain from members that err in different places. Written to
``<root>/results/diversity/`` (results.json, table.md) under a temp name, then renamed.
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
from pathlib import Path

import numpy as np
import torch

from common.entry import one_line_errors
from common.errors import ExperimentError
from common.markdown import table
from data.targets import load_targets
from ensemble.proposals import load_proposals
from experiments.results import write_folder
from metrics import min_ade
from metrics.ranking import devkit_mode_order

FAMILIES = ("lapred", "laformer", "pgp")
MODES = 10  # top-k mode sets compared by the chamfer distance
K = 5  # minADE_K whose per-agent errors are correlated
_SEED = re.compile(r"seed=(\d+)$")


def find_members(root: Path, split: str, variant: str) -> list[tuple[str, int, Path]]:
    """(family, seed, proposal file) of every member with proposals for ``split``."""
    found = []
    for family in FAMILIES:
        for folder in sorted((root / "members" / family / variant).glob("seed=*")):
            match = _SEED.search(folder.name)
            path = folder / "proposals" / f"{split}.npz"
            if match and path.is_file():
                found.append((family, int(match.group(1)), path))
    return sorted(found, key=lambda m: (FAMILIES.index(m[0]), m[1]))


def top_modes(traj: np.ndarray, prob: np.ndarray, count: int) -> np.ndarray:
    """The ``count`` most probable modes (devkit order) of the first pass: [A, count, T, 2]."""
    order = devkit_mode_order(torch.from_numpy(prob[:, 0]))[:, :count].numpy()
    return np.take_along_axis(traj[:, 0], order[:, :, None, None], axis=1)


def chamfer_ade(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Symmetric chamfer ADE [A] between mode sets a [A, N, T, 2] and b [A, M, T, 2]."""
    ta, tb = torch.from_numpy(a).double(), torch.from_numpy(b).double()
    gap = (ta.unsqueeze(2) - tb.unsqueeze(1)).norm(dim=-1).mean(-1)  # [A, N, M]
    return (0.5 * (gap.amin(2).mean(1) + gap.amin(1).mean(1))).numpy()


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    x, y = x - x.mean(), y - y.mean()
    denom = np.sqrt((x * x).sum() * (y * y).sum())
    return float((x * y).sum() / denom) if denom > 0 else float("nan")


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def build_report(root: str | Path, split: str = "val", variant: str = "deterministic") -> dict:
    root = Path(root)
    found = find_members(root, split, variant)
    if len({family for family, _, _ in found}) < 2:
        raise ExperimentError(
            f"diversity: fewer than two families with {split} proposals under "
            f"{root}/members/<{'|'.join(FAMILIES)}>/{variant}/; train members first "
            "(python train.py -m model=lapred,laformer,pgp seed=0,1)"
        )
    members = []
    targets = None
    for family, seed, path in found:
        proposals = load_proposals(path)
        if targets is None:
            targets = load_targets(root, proposals.meta["data_hash"], split)
        if list(proposals.tokens) != list(targets.tokens):
            raise ExperimentError(f"{path}: proposal tokens differ from the {split} targets")
        pred = torch.from_numpy(proposals.traj[:, 0]).double()
        prob = torch.from_numpy(proposals.prob[:, 0]).double()
        error = min_ade(pred, prob, torch.from_numpy(targets.gt).double(), K).numpy()
        modes = top_modes(proposals.traj, proposals.prob, MODES)
        members.append({"family": family, "seed": seed, "error": error, "modes": modes})

    pairs = []
    for a, b in itertools.combinations(members, 2):
        pairs.append(
            {
                "a": f"{a['family']}/seed={a['seed']}",
                "b": f"{b['family']}/seed={b['seed']}",
                "same_family": a["family"] == b["family"],
                "correlation": pearson(a["error"], b["error"]),
                "chamfer": float(chamfer_ade(a["modes"], b["modes"]).mean()),
            }
        )

    def summary(key: str) -> dict:
        within = _mean([p[key] for p in pairs if p["same_family"]])
        across = _mean([p[key] for p in pairs if not p["same_family"]])
        out = {"within": within, "across": across}
        if within is not None and across is not None:
            out["across_minus_within"] = across - within
            out["across_over_within"] = across / within if within else None
        return out

    families = sorted({m["family"] for m in members}, key=FAMILIES.index)
    per_family = np.stack(
        [np.mean([m["error"] for m in members if m["family"] == f], axis=0) for f in families]
    )  # [families, A]: per agent, the family's minADE_K averaged over its seeds
    best_on_average = families[int(per_family.mean(1).argmin())]
    best_per_agent = per_family.argmin(0)
    share = {f: float((best_per_agent == i).mean()) for i, f in enumerate(families)}
    return {
        "name": "diversity",
        "split": split,
        "variant": variant,
        "agents": len(targets.tokens),
        "members": [f"{m['family']}/seed={m['seed']}" for m in members],
        "metric": f"minADE_{K}",
        "correlation": summary("correlation"),
        "chamfer": summary("chamfer"),
        "family_mean_minADE": {f: float(per_family[i].mean()) for i, f in enumerate(families)},
        "best_on_average": best_on_average,
        "share_best": share,
        "share_other_family_best": 1.0 - share[best_on_average],
        "pairs": pairs,
    }


def _cell(value, fmt: str = "{:.3f}") -> str:
    return "n/a" if value is None else fmt.format(value)


def markdown(report: dict) -> str:
    c, d = report["correlation"], report["chamfer"]
    measures = [
        [
            f"Pearson correlation of per-agent {report['metric']}",
            _cell(c["within"]),
            _cell(c["across"]),
            _cell(c.get("across_minus_within")),
            "",
        ],
        [
            f"symmetric chamfer ADE of top-{MODES} modes (m)",
            _cell(d["within"]),
            _cell(d["across"]),
            "",
            _cell(d.get("across_over_within"), "{:.2f}x"),
        ],
    ]
    families = [
        [family, f"{value:.3f}", f"{100 * report['share_best'][family]:.1f}%"]
        for family, value in report["family_mean_minADE"].items()
    ]
    header = ["measure", "within a family", "across families", "across - within"]
    lines = [
        f"Diversity of the {report['variant']} members on {report['split']} "
        f"({report['agents']} targets, {len(report['members'])} members).",
        "",
        table([*header, "across / within"], measures),
        "",
        f"Best family on average: {report['best_on_average']}; another family is best on "
        f"{100 * report['share_other_family_best']:.1f}% of the agents.",
        "",
        table(
            [
                "family",
                f"mean {report['metric']} (seed-averaged per agent)",
                "share of agents best",
            ],
            families,
        ),
    ]
    return "\n".join(lines) + "\n"


def write(root: str | Path, report: dict) -> Path:
    """results/diversity/{results.json, table.md}, written under a temp name and renamed."""

    def files(folder: Path) -> None:
        record = {**report, "markdown": markdown(report)}
        (folder / "results.json").write_text(json.dumps(record, indent=2))
        (folder / "table.md").write_text(markdown(report))

    return write_folder(Path(root) / "results", "diversity", files)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.diversity", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--root", type=Path, default=Path("artifacts"))
    parser.add_argument("--split", default="val")
    parser.add_argument("--variant", default="deterministic")
    args = parser.parse_args(argv)
    with one_line_errors("experiments.diversity"):
        report = build_report(args.root, args.split, args.variant)
        out = write(args.root, report)
    print(markdown(report))
    print(f"written to {out}/")


if __name__ == "__main__":
    main()
