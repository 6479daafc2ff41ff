"""The map-aware risk (the paper's future work): MBRM on expected minADE + lambda x off-road
penalty, swept over lambda, scored with the devkit's OffRoadRate of each selection.

Findings: the off-road rate of the pooled proposals; per k the lowest rate and its lambda
against plain MBRM (lambda = 0); the first lambda that cuts the rate to OFFROAD_SHARE of
plain MBRM's at every k while keeping minADE at the smallest k within MINADE_WITHIN of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from common.errors import ExperimentError
from common.markdown import fixed, table
from common.progress import progress_bar
from common.settings import setting
from experiments.config import ExperimentConfig
from experiments.figures import figure_map_risk
from experiments.workbench import Outcome, Workbench, members_record, row
from metrics.drivable_field import drivable_field
from sampling import OffroadField

OFFROAD_SHARE = 0.5  # a lambda that at least halves plain MBRM's off-road rate ...
MINADE_WITHIN = 0.02  # ... at a minADE within 2% of plain MBRM's
METRICS = ("offroad", "minADE", "minFDE", "MR")


@dataclass
class Schema(ExperimentConfig):
    """MBRM (``method``) with risk {ade: 1, offroad: lambda} for each of ``lambdas``."""

    name: str = "map_risk"
    method: str = "mbrm_map"
    plain: str = "mbrm"  # the sampler of lambda = 0
    ks: list[int] = setting([5, 10], ge=1, each=True)
    lambdas: list[float] = setting([0.0, 0.25, 0.5, 1.0, 2.0, 5.0], ge=0, each=True)
    resolution: float = setting(0.5, gt=0)  # metres per cell of the drivable-area SDF
    margin: float = setting(50.0, ge=0)  # metres of off-road border around the drivable area
    sigma: float = setting(0.5, gt=0)  # metres: the width of the softplus penalty


def samplers(experiment) -> list[str]:
    return [experiment.method, experiment.plain]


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


def run(bench: Workbench) -> Outcome:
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
        "plain": exp.plain,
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


def findings(results: dict) -> dict:
    rows = [r for r in results["rows"] if "lambda" in r]
    by = {(r["lambda"], r["k"]): r for r in rows}
    ks, lambdas = sorted({r["k"] for r in rows}), sorted({r["lambda"] for r in rows})
    pooled = next((r for r in results["rows"] if "lambda" not in r), None)
    out: dict = {
        "pooled": pooled and {"proposals": pooled["k"], "offroad": pooled["offroad"]},
        "lowest": [],
        "criteria": {"offroad_share": OFFROAD_SHARE, "minADE_k": ks[0], "within": MINADE_WITHIN},
    }
    if 0.0 not in lambdas:
        return out
    plain = {k: by[(0.0, k)] for k in ks}
    for k in ks:
        best = min(lambdas, key=lambda lam, k=k: by[(lam, k)]["offroad"])
        out["lowest"].append(
            {
                "k": k,
                "plain": {m: plain[k][m] for m in ("offroad", "minADE")},
                "lambda": best,
                "best": {m: by[(best, k)][m] for m in ("offroad", "minADE")},
            }
        )
    good = [
        lam
        for lam in lambdas
        if lam > 0
        and all(by[(lam, k)]["offroad"] <= OFFROAD_SHARE * plain[k]["offroad"] for k in ks)
        and by[(lam, ks[0])]["minADE"] <= (1 + MINADE_WITHIN) * plain[ks[0]]["minADE"]
    ]
    out["first_good_lambda"] = good[0] if good else None
    return out


def markdown(results: dict) -> str:
    rows = [r for r in results["rows"] if "lambda" in r]
    by = {(r["lambda"], r["k"]): r for r in rows}
    ks, lambdas = sorted({r["k"] for r in rows}), sorted({r["lambda"] for r in rows})
    found, plain = results["findings"], results["plain"]
    lines = [
        [f"{lam:g}" + (f" (plain {plain})" if lam == 0 else "")]
        + [fixed(by[(lam, k)][m]) for k in ks for m in METRICS]
        for lam in lambdas
    ]
    text = [table(["lambda"] + [f"{m}_{k}" for k in ks for m in METRICS], lines), ""]
    if found["pooled"]:
        text.append(
            f"- The pooled proposals themselves ({found['pooled']['proposals']} per agent): "
            f"off-road rate {fixed(found['pooled']['offroad'])}."
        )
    for low in found["lowest"]:
        k = low["k"]
        text.append(
            f"- k = {k}: plain {plain} leaves the road on {fixed(low['plain']['offroad'])} of its "
            f"selections; the lowest rate is {fixed(low['best']['offroad'])} at lambda = "
            f"{low['lambda']:g} (minADE_{k} {fixed(low['best']['minADE'])} vs "
            f"{fixed(low['plain']['minADE'])})."
        )
    if found["lowest"]:
        c = found["criteria"]
        within, share, k = f"{c['within']:.0%}", f"{c['offroad_share']:.0%}", c["minADE_k"]
        good = found["first_good_lambda"]
        text.append(
            f"- At lambda = {good:g} the off-road rate is at most {share} of plain {plain}'s at "
            f"every k with minADE_{k} within {within} of it."
            if good is not None
            else f"- No lambda cuts the off-road rate to {share} of plain {plain}'s at every k "
            f"while keeping minADE_{k} within {within} of it."
        )
    return "\n".join(text)
