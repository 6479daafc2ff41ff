"""The proposal sweep (Fig. 2): more members per family, more pooled proposals."""

from __future__ import annotations

from pathlib import Path

from common.progress import progress_bar
from ensemble.members import LoadedMember, MemberSpec, available_seeds, require_member
from experiments.figures import figure2
from experiments.workbench import Outcome, Workbench, members_record, row


def run_proposal_sweep(bench: Workbench) -> Outcome:
    """1..max_members_per_family seeds of each family pooled, each of ``experiment.methods``,
    relative to the base (one member with one method)."""
    cfg = bench.cfg
    exp = cfg.experiment
    split = cfg.split
    variant = exp.variant
    families = list(exp.families)
    wanted = exp.max_members_per_family
    notes: list[str] = []
    available = {}
    for family in families:
        seeds = set(available_seeds(bench.root, family, variant, split))
        count = 0
        while count in seeds:
            count += 1
        available[family] = count
    usable = min(wanted, *available.values())
    if usable == 0:
        empty = next(f for f in families if available[f] == 0)
        require_member(bench.root, MemberSpec(empty, variant, 0), split)  # raises with the command
    if usable < wanted:
        notes.append(
            f"only {usable} members per family have {split} proposals (seeds 0..{usable - 1}; "
            f"found {available}); the sweep stops at {usable} of the requested {wanted}"
        )

    base_spec = MemberSpec(exp.base.model, variant, exp.base.seed)
    base_method = exp.base.method
    base_members = bench.members([base_spec], split)
    base_scorer = bench.scorer(base_members, split, all_metrics=exp.get("all_metrics", False))
    base_pooled = bench.pooled(base_members, base_scorer)
    base_sampler = bench.sampler(base_method)
    base: dict[int, dict] = {}
    rows: list[dict] = []
    for k in bench.ks:
        base[k] = base_scorer.score(bench.select(base_sampler, base_pooled, k), k)
        rows.append(
            row(
                base_method,
                f"base: {base_spec}",
                k,
                base[k],
                proposals=base_pooled.num_proposals,
                delta_minADE=0.0,
                delta_minFDE=0.0,
            )
        )

    methods = list(exp.methods)
    samplers = {m: bench.sampler(m) for m in methods}
    all_members: dict[MemberSpec, LoadedMember] = {base_spec: base_members[0]}
    jobs = [(n, m) for n in range(1, usable + 1) for m in methods]
    for n, method in progress_bar(jobs, desc="proposal sweep"):
        specs = [MemberSpec(f, variant, s) for s in range(n) for f in families]
        members = bench.members(specs, split)
        all_members.update({m.spec: m for m in members})
        scorer = bench.scorer(members, split, all_metrics=exp.get("all_metrics", False))
        pooled = bench.pooled(members, scorer)
        for k in bench.ks:
            scores = scorer.score(bench.select(samplers[method], pooled, k), k)
            rows.append(
                row(
                    method,
                    f"{n}x{{{', '.join(families)}}}",
                    k,
                    scores,
                    proposals=pooled.num_proposals,
                    members_per_family=n,
                    delta_minADE=scores["minADE"] - base[k]["minADE"],
                    delta_minFDE=scores["minFDE"] - base[k]["minFDE"],
                )
            )

    def figures(folder: Path) -> None:
        figure2(
            folder / "fig2.png", rows, methods, bench.ks, base_label=f"{base_spec} {base_method}"
        )

    results = {
        "name": None,
        "experiment": "proposal_sweep",
        "split": split,
        "members": members_record(list(all_members.values())),
        "rows": rows,
        "members_per_family": usable,
        "requested_members_per_family": wanted,
        "notes": notes,
    }
    return Outcome(results, figures, None, notes)
