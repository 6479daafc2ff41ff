"""Table II: ensemble compositions (configs/ensemble/*.yaml), each with the same samplers
(the paper's "ours" is Algorithm 1, mbrm_paper; mbrm is the project's k-median solver)."""

from __future__ import annotations

from common.config_groups import group_config
from common.progress import progress_bar
from ensemble.members import LoadedMember, MemberSpec, resolve_members
from experiments.workbench import Outcome, Workbench, members_record, row


def run_table2(bench: Workbench) -> Outcome:
    """Each sampler of ``experiment.methods`` on each ensemble of ``experiment.compositions``."""
    cfg = bench.cfg
    split = cfg.split
    samplers = {method: bench.sampler(method) for method in cfg.experiment.methods}
    rows: list[dict] = []
    all_members: dict[MemberSpec, LoadedMember] = {}
    for name in progress_bar(cfg.experiment.compositions, desc="compositions"):
        specs = resolve_members(group_config("ensemble", name))
        members = bench.members(specs, split)
        all_members.update({m.spec: m for m in members})
        scorer = bench.scorer(members, split, all_metrics=cfg.experiment.get("all_metrics", False))
        pooled = bench.pooled(members, scorer)
        for method, sampler in samplers.items():
            for k in bench.ks:
                selection = bench.select(sampler, pooled, k)
                rows.append(
                    row(
                        method,
                        name,
                        k,
                        scorer.score(selection, k),
                        proposals=pooled.num_proposals,
                        q_risk=bench.risk(selection, pooled),
                    )
                )
    results = {
        "name": None,
        "experiment": "table2",
        "split": split,
        "members": members_record(list(all_members.values())),
        "rows": rows,
        "notes": [],
    }
    return Outcome(results)
