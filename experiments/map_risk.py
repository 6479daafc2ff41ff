"""The map-aware risk (the paper's future work): MBRM on expected minADE + lambda x off-road
penalty, swept over lambda, scored with the devkit's OffRoadRate of each selection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from common.progress import progress_bar
from experiments.errors import ExperimentError
from experiments.figures import figure_map_risk
from experiments.workbench import Outcome, Workbench, members_record, row
from metrics.drivable_field import drivable_field
from sampling import OffroadField


def offroad_field(targets, origin: torch.Tensor, resolution: float, margin: float, sigma: float):
    """The sampler's OffroadField for a split's targets: one SDF grid per map in use (padded
    to one shape with an off-road value), each agent's map, and its target-centred offset."""
    if targets.dataroot is None:
        raise ExperimentError(
            f"{targets.path}: the targets name no dataroot, so there is no map for the "
            "map-aware risk; rebuild the cache with python -m data.preprocess"
        )
    names = sorted(set(targets.map_name))
    fields = [drivable_field(targets.dataroot, name, resolution, margin) for name in names]
    height = max(f.sdf.shape[0] for f in fields)
    width = max(f.sdf.shape[1] for f in fields)
    grid = np.full((len(fields), height, width), margin + resolution, dtype=np.float32)
    for i, f in enumerate(fields):
        grid[i, : f.sdf.shape[0], : f.sdf.shape[1]] = f.sdf
    index = torch.as_tensor([names.index(n) for n in targets.map_name], dtype=torch.long)
    return OffroadField(
        torch.from_numpy(grid),
        torch.tensor([f.origin for f in fields], dtype=torch.float64),
        resolution,
        index,
        origin.double().cpu(),
        sigma,
    )


def run_map_risk(bench: Workbench) -> Outcome:
    """``experiment.method`` with risk {ade: 1, offroad: lambda} for every lambda > 0, and
    ``experiment.plain`` for lambda = 0, at each of ``experiment.ks``; also the off-road
    rate of the pooled proposals themselves."""
    cfg = bench.cfg
    exp = cfg.experiment
    split = cfg.split
    run = bench.ensemble()
    ens_cfg, members, scorer, pooled = run.config, run.members, run.scorer, run.pooled
    if not scorer.offroad:
        raise ExperimentError("experiment=map_risk scores off-road rates: set offroad=true")
    field = offroad_field(scorer.targets, scorer.origin, exp.resolution, exp.margin, exp.sigma)
    rows = []
    for lam in progress_bar(list(exp.lambdas), desc="map risk lambda"):
        sampler = (  # lambda = 0 is plain MBRM, exactly as Table I runs it
            bench.sampler(exp.plain)
            if lam == 0
            else bench.sampler(exp.method, risk={"ade": 1.0, "offroad": float(lam)})
        )
        for k in exp.ks:
            pooled.require_k(k)
            torch.manual_seed(cfg.seed)
            selection = sampler(pooled.traj, pooled.weight, k, field=field)
            rows.append(
                row(
                    exp.plain if lam == 0 else exp.method,
                    ens_cfg["name"],
                    k,
                    scorer.score(selection, k),
                    q_risk=bench.risk(selection, pooled),
                    **{"lambda": float(lam)},
                )
            )
    proposals = _pooled_offroad(scorer, pooled)
    rows.append(row("pooled proposals (all)", ens_cfg["name"], pooled.num_proposals, proposals))

    def figures(folder: Path) -> None:
        figure_map_risk(folder / "map_risk.png", rows, list(exp.ks))

    results = {
        "name": None,
        "experiment": "map_risk",
        "split": split,
        "members": members_record(members),
        "rows": rows,
        "field": {"resolution": exp.resolution, "margin": exp.margin, "sigma": exp.sigma},
        "notes": [],
    }
    return Outcome(results, figures)


def _pooled_offroad(scorer, pooled) -> dict:
    """The devkit's off-road rate over every pooled proposal (padding excluded)."""
    from metrics import offroad_rate

    names, root = scorer.targets.map_name, str(scorer.targets.dataroot)
    every = scorer.to_global(pooled.traj).cpu()
    valid = (pooled.weight > 0).cpu()
    if bool(valid.all()):
        return {"offroad": float(offroad_rate(every, names, root).double().mean())}
    rates = [
        float(offroad_rate(every[a : a + 1, valid[a]], [names[a]], root)[0])
        for a in range(every.shape[0])
    ]
    return {"offroad": float(np.mean(rates))}
