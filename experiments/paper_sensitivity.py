"""Algorithm 1 over a grid of its settings (steps x lr x init), next to the default solver."""

from __future__ import annotations

import itertools
import time

from common.progress import progress_bar
from experiments.workbench import Outcome, Workbench, members_record, row


def run_paper_sensitivity(bench: Workbench) -> Outcome:
    """q-risk, minADE_k, minFDE_k and seconds per setting and k on ``cfg.ensemble``."""
    cfg = bench.cfg
    exp = cfg.experiment
    split = cfg.split
    run = bench.ensemble()
    ens_cfg, members, scorer, pooled = run.config, run.members, run.scorer, run.pooled
    grid = list(itertools.product(exp.steps, exp.lr, exp.init))
    jobs = [(exp.reference, {})] + [
        (exp.solver, {"steps": s, "lr": lr, "init": init}) for s, lr, init in grid
    ]
    rows = []
    for name, settings in progress_bar(jobs, desc="Algorithm 1 settings"):
        sampler = bench.sampler(name, **settings)
        label = (
            name
            if not settings
            else f"{name} (steps={settings['steps']}, lr={settings['lr']}, init={settings['init']})"
        )
        for k in bench.ks:
            started = time.perf_counter()
            selection = bench.select(sampler, pooled, k)
            seconds = time.perf_counter() - started
            rows.append(
                row(
                    label,
                    ens_cfg["name"],
                    k,
                    scorer.score(selection, k),
                    q_risk=bench.risk(selection, pooled),
                    seconds=seconds,
                    solver=name,
                    **settings,
                )
            )
    results = {
        "name": None,
        "experiment": "paper_sensitivity",
        "split": split,
        "members": members_record(members),
        "rows": rows,
        "grid": {"steps": list(exp.steps), "lr": list(exp.lr), "init": list(exp.init)},
        "notes": [],
    }
    return Outcome(results)
