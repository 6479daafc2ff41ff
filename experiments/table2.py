"""Table II: ensemble compositions (configs/ensemble/*.yaml), each with the same sampler."""

from __future__ import annotations

from common.config_groups import group_config
from common.progress import progress_bar
from ensemble.members import LoadedMember, MemberSpec, resolve_members
from experiments.workbench import Outcome, Workbench, members_record, row


def run_table2(bench: Workbench) -> Outcome:
    """One sampler (``experiment.method``) on each ensemble of ``experiment.compositions``."""
    cfg = bench.cfg
    split = cfg.split
    method = cfg.experiment.method
    sampler = bench.sampler(method)
    rows: list[dict] = []
    all_members: dict[MemberSpec, LoadedMember] = {}
    for name in progress_bar(cfg.experiment.compositions, desc="compositions"):
        specs = resolve_members(group_config("ensemble", name))
        members = bench.members(specs, split)
        all_members.update({m.spec: m for m in members})
        scorer = bench.scorer(members, split)
        pooled = bench.pooled(members, scorer)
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
