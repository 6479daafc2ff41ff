"""Table I: every sampler on one ensemble, next to each member family and the oracle."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from common.progress import progress_bar
from ensemble.members import MemberSpec
from ensemble.pool import PooledSet
from experiments.figures import figure1
from experiments.samplers import sampler_family
from experiments.scoring import Scorer, aggregate_over_seeds
from experiments.tuning import fitted_member_weights, tune_nms_thresholds
from experiments.workbench import Outcome, Workbench, members_record, row
from sampling import Selection


def run_table1(bench: Workbench) -> Outcome:
    """Every sampler of ``samplers`` on one ensemble, each member family's own Top-k, the
    oracle, and optionally fitted member weights and a devkit submission."""
    cfg = bench.cfg
    split = cfg.split
    run = bench.ensemble()
    members, scorer, pooled = run.members, run.scorer, run.pooled
    ens_name = run.name
    specs = [m.spec for m in members]
    for k in bench.ks:
        pooled.require_k(k)
    notes: list[str] = []

    thresholds, tuning = (
        tune_nms_thresholds(bench, specs) if "nms_kmeans" in list(cfg.samplers) else ({}, None)
    )
    rows: list[dict] = []
    selections: dict[tuple[str, int], Selection] = {}
    jobs = [(name, k) for name in cfg.samplers for k in bench.ks]
    for name, k in progress_bar(jobs, desc=f"samplers on {ens_name}"):
        overrides = (
            {cfg.nms_threshold_option: thresholds[k]}
            if sampler_family(name) == "nms_kmeans"
            else {}
        )
        sampler = bench.sampler(name, **overrides)
        selection = bench.select(sampler, pooled, k)
        selections[(name, k)] = selection
        extra = {"q_risk": bench.risk(selection, pooled)}
        if overrides:
            extra["nms_threshold"] = thresholds[k]
        rows.append(row(name, ens_name, k, scorer.score(selection, k), **extra))

    weights_record = None
    if cfg.member_weights.fit:
        weights = fitted_member_weights(bench, specs)
        weights_record = {str(s): float(w) for s, w in zip(specs, weights)}
        fitted = bench.pooled(members, scorer, member_weights=weights)
        method = cfg.member_weights.method
        sampler = bench.sampler(method)
        for k in progress_bar(bench.ks, desc="fitted member weights", leave=False):
            selection = bench.select(sampler, fitted, k)
            rows.append(
                row(
                    f"{method} (fitted member weights)",
                    ens_name,
                    k,
                    scorer.score(selection, k),
                    q_risk=bench.risk(selection, pooled),
                )
            )

    rows += family_topk_rows(bench, specs, split)
    rows += oracle_rows(bench, scorer, notes)

    submission_writer = None
    if cfg.submission:
        submission_rows, submission_writer = submission_rows_and_writer(
            bench, pooled, scorer, ens_name
        )
        rows += submission_rows

    def figures(folder: Path) -> None:
        if cfg.figure1.enabled:
            figure1(folder / "fig1.png", pooled, selections, scorer, cfg.figure1)

    results = {
        "name": None,  # filled by evaluate.py
        "experiment": "table1",
        "split": split,
        "members": members_record(members),
        "rows": rows,
        "nms_threshold": {str(k): v for k, v in thresholds.items()},
        "nms_tuning": tuning,
        "member_weights": weights_record,
        "notes": notes,
    }
    return Outcome(results, figures, submission_writer, notes)


def family_topk_rows(bench: Workbench, specs: list[MemberSpec], split: str) -> list[dict]:
    """Each member family's own Top-k (its own probabilities): mean ± std over its seeds, and
    its best seed at each k (lowest minADE_k)."""
    families: dict[str, list[MemberSpec]] = {}
    for spec in specs:
        families.setdefault(spec.family, []).append(spec)
    sampler = bench.sampler(bench.cfg.member_method)
    rows = []
    for family, family_specs in progress_bar(families.items(), desc="single members", leave=False):
        for k in bench.ks:
            per_seed = []
            for spec in family_specs:
                members = bench.members([spec], split)
                scorer = bench.scorer(members, split)
                selection = bench.select(sampler, bench.pooled(members, scorer), k)
                per_seed.append(scorer.score(selection, k))
            rows.append(
                row(
                    bench.cfg.member_method,
                    family,
                    k,
                    aggregate_over_seeds(per_seed),
                    seeds=[s.seed for s in family_specs],
                )
            )
            # The paper reports the best of its runs: the seed with the lowest minADE_k.
            best = min(range(len(per_seed)), key=lambda i: per_seed[i]["minADE"])
            rows.append(
                row(
                    f"{bench.cfg.member_method} (best seed)",
                    family,
                    k,
                    per_seed[best],
                    seed=family_specs[best].seed,
                )
            )
    return rows


def oracle_rows(bench: Workbench, scorer: Scorer, notes: list[str]) -> list[dict]:
    if not bench.cfg.oracle:
        return []
    if scorer.oracle is None:
        notes.append("no oracle futures in the targets: true_* metrics and the oracle row are null")
        return []
    futures = scorer.oracle
    weight = torch.full(futures.shape[:2], 1.0 / futures.shape[1], device=futures.device)
    sampler = bench.sampler("oracle")
    rows = []
    for k in bench.ks:
        if k > futures.shape[1]:
            notes.append(f"oracle row skipped at k={k}: only {futures.shape[1]} oracle futures")
            continue
        selection = bench.select(sampler, PooledSet([], futures, weight, np.zeros((0, 2))), k)
        rows.append(row("oracle", "true distribution", k, scorer.score(selection, k)))
    return rows


def submission_rows_and_writer(
    bench: Workbench, pooled: PooledSet, scorer: Scorer, ens_name: str
) -> tuple[list[dict], Callable[[Path], None]]:
    """One ordered list of max(k) modes per agent, scored at every k as the devkit does."""
    cfg = bench.cfg.submission_options
    method = cfg.method
    size = max(bench.ks)
    sampler = bench.sampler(method, **dict(cfg.overrides or {}))
    selection = bench.select(sampler, pooled, size)
    label = f"{method} (submission, one list of {size})"
    rows = [
        row(label, ens_name, k, scorer.score(selection, k, offroad_over_all=True)) for k in bench.ks
    ]
    pred_global = scorer.to_global(selection.traj).cpu().numpy()
    prob = selection.prob.cpu().numpy()

    def write(folder: Path) -> None:
        from metrics.submission import write_submission

        write_submission(folder / "submission.json", scorer.targets.tokens, pred_global, prob)

    return rows, write
