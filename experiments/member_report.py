"""How good and how different the trained members are, family by family.

    python -m experiments.member_report [--root artifacts] [--split val]

For every family under ``<root>/members/<model>/deterministic/``: the official metrics of
each seed's own proposals (mean and spread over seeds), then per pair of families the mean
distance between their top-1 endpoints and the share more than 2 m apart. Written to
``<root>/results/members/`` (table.md, results.json with its markdown) atomically.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
import torch

from common.entry import one_line_errors
from common.errors import ExperimentError
from common.markdown import table
from data.targets import load_targets
from ensemble.members import MemberSpec, available_seeds, load_members
from experiments import diversity
from experiments.results import write_folder
from metrics import min_ade, min_fde, miss_rate, offroad_rate
from metrics.ranking import devkit_mode_order

FAMILIES = ("cv", "lapred", "laformer", "pgp")
COLUMNS = ("minADE_1", "minADE_5", "minADE_10", "minFDE_1", "MR_5", "MR_10", "offroad")


def member_metrics(traj: np.ndarray, prob: np.ndarray, targets) -> dict[str, float]:
    pred, p = torch.from_numpy(traj[:, 0]).double(), torch.from_numpy(prob[:, 0]).double()
    gt = torch.from_numpy(targets.gt).double()
    row = {f"minADE_{k}": float(min_ade(pred, p, gt, k).mean()) for k in (1, 5, 10)}
    row["minFDE_1"] = float(min_fde(pred, p, gt, 1).mean())
    row.update({f"MR_{k}": float(miss_rate(pred, p, gt, k).mean()) for k in (5, 10)})
    row["offroad"] = (
        float(offroad_rate(pred, targets.map_name, targets.dataroot).mean())
        if targets.dataroot is not None
        else float("nan")
    )
    return row


def top1_endpoints(traj: np.ndarray, prob: np.ndarray) -> np.ndarray:
    order = devkit_mode_order(torch.from_numpy(prob[:, 0]))[:, 0].numpy()
    return traj[np.arange(len(order)), 0, order, -1]  # [A, 2]


def build_report(root: Path, split: str) -> dict:
    members, families = {}, {}
    for family in FAMILIES:
        seeds = available_seeds(root, family, "deterministic", split)
        if seeds:
            specs = [MemberSpec(family, "deterministic", s) for s in seeds]
            members[family] = load_members(root, specs, split)
    if not members:
        raise ExperimentError(
            f"no trained members under {root}/members: train some first (python train.py ...)"
        )
    first = next(iter(members.values()))[0]
    targets = load_targets(root, first.proposals.meta["data_hash"], split)
    if list(first.proposals.tokens) != list(targets.tokens):
        raise ExperimentError(f"{first.spec}: proposal tokens differ from the {split} targets")
    endpoints = {}
    for family, loaded in members.items():
        rows = [member_metrics(m.proposals.traj, m.proposals.prob, targets) for m in loaded]
        families[family] = {
            "seeds": [m.spec.seed for m in loaded],
            "mean": {c: float(np.mean([r[c] for r in rows])) for c in COLUMNS},
            "std": {c: float(np.std([r[c] for r in rows])) for c in COLUMNS},
            "per_seed": rows,
        }
        endpoints[family] = [top1_endpoints(m.proposals.traj, m.proposals.prob) for m in loaded]
    pairs = []
    for a, b in itertools.combinations([f for f in members if f != "cv"], 2):
        gaps = np.concatenate(
            [np.linalg.norm(x - y, axis=-1) for x in endpoints[a] for y in endpoints[b]]
        )
        pairs.append(
            {
                "pair": f"{a} / {b}",
                "mean_top1_endpoint_gap": float(gaps.mean()),
                "share_over_2m": float((gaps > 2).mean()),
            }
        )
    for family in members:
        seeds = endpoints[family]
        if len(seeds) > 1:
            gaps = np.concatenate(
                [np.linalg.norm(x - y, axis=-1) for x, y in itertools.combinations(seeds, 2)]
            )
            pairs.append(
                {
                    "pair": f"{family} / {family} (other seed)",
                    "mean_top1_endpoint_gap": float(gaps.mean()),
                    "share_over_2m": float((gaps > 2).mean()),
                }
            )
    return {"split": split, "agents": len(targets.tokens), "families": families, "diversity": pairs}


def markdown(report: dict) -> str:
    families = report["families"]
    text = [
        f"Members on {report['split']} ({report['agents']} targets): each seed's own proposals, "
        "official metrics, mean ± spread (std) over seeds.",
        "",
        table(
            ["family", "seeds", *COLUMNS],
            [
                [family, len(info["seeds"])]
                + [f"{info['mean'][c]:.3f} ± {info['std'][c]:.3f}" for c in COLUMNS]
                for family, info in families.items()
            ],
        ),
    ]
    if "cv" in families:
        cv, relative = families["cv"]["mean"], ("minADE_5", "MR_5", "minFDE_1")
        lines = [
            [family] + [f"{100 * (info['mean'][c] / cv[c] - 1):+.0f}%" for c in relative]
            for family, info in families.items()
            if family != "cv"
        ]
        text += ["", "Relative to cv (negative = better):", "", table(["family", *relative], lines)]
    lines = [
        [p["pair"], f"{p['mean_top1_endpoint_gap']:.2f}", f"{100 * p['share_over_2m']:.0f}%"]
        for p in report["diversity"]
    ]
    header = ["pair", "mean top-1 endpoint gap (m)", "share > 2 m apart"]
    text += ["", "Disagreement between members (top-1 endpoints, all seed pairs):", ""]
    return "\n".join([*text, table(header, lines)]) + "\n"


def write(root: Path, report: dict) -> Path:
    def files(folder: Path) -> None:
        (folder / "table.md").write_text(markdown(report))
        record = {**report, "name": "members", "markdown": markdown(report)}
        (folder / "results.json").write_text(json.dumps(record, indent=2))

    return write_folder(root / "results", "members", files)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("artifacts"))
    parser.add_argument("--split", default="val")
    args = parser.parse_args()
    with one_line_errors("experiments.member_report"):
        report = build_report(args.root, args.split)
        out = write(args.root, report)
        spread = diversity.build_report(args.root, args.split)
        spread_out = diversity.write(args.root, spread)
    print(markdown(report))
    print(f"written to {out}/\n")
    print(diversity.markdown(spread))
    print(f"written to {spread_out}/")


if __name__ == "__main__":
    main()
