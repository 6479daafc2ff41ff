"""Experiments by ``experiment.name`` (configs/experiment/*.yaml): Workbench -> Outcome."""

from experiments.map_risk import run_map_risk
from experiments.paper_sensitivity import run_paper_sensitivity
from experiments.pgp_aggregator import run_pgp_aggregator
from experiments.proposal_sweep import run_proposal_sweep
from experiments.table1 import run_table1
from experiments.table2 import run_table2

EXPERIMENTS = {
    "table1": run_table1,
    "table2": run_table2,
    "proposal_sweep": run_proposal_sweep,
    "paper_sensitivity": run_paper_sensitivity,
    "map_risk": run_map_risk,
    "pgp_aggregator": run_pgp_aggregator,
}
