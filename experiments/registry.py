"""Experiments by ``experiment.name`` (configs/experiment/*.yaml): Workbench -> Outcome.

Each is imported when it runs: some pull in heavy modules (the map-aware risk the devkit's
map tools, the PGP aggregator the member models) that the others never need."""

from __future__ import annotations

import importlib
from collections.abc import Callable

EXPERIMENTS = {
    "table1": "experiments.table1:run_table1",
    "table2": "experiments.table2:run_table2",
    "proposal_sweep": "experiments.proposal_sweep:run_proposal_sweep",
    "paper_sensitivity": "experiments.paper_sensitivity:run_paper_sensitivity",
    "map_risk": "experiments.map_risk:run_map_risk",
    "pgp_aggregator": "experiments.pgp_aggregator:run_pgp_aggregator",
}


def experiment(name: str) -> Callable:
    """The ``run_*`` function of experiment ``name`` (a key of EXPERIMENTS)."""
    module, function = EXPERIMENTS[name].split(":")
    return getattr(importlib.import_module(module), function)
