"""MBRM inside PGP: the same trained PGP members turn their decoded samples into modes with
k-means (PGP's own aggregator) or with the default MBRM solver (uniform sample weights),
scored one by one with Top-k, then pooled into the ensemble with MBRM on top.

The k-means run re-predicts exactly what train.py wrote (same per-batch seeds); the check
is in the results' ``notes``. Inference time is the median milliseconds per predict batch.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from hydra.utils import get_class, instantiate
from omegaconf import OmegaConf

from common.progress import progress_bar
from ensemble.checkpoints import read_member
from ensemble.inference import member_proposals
from ensemble.members import LoadedMember
from ensemble.proposals import ProposalSet
from experiments.errors import ExperimentError
from experiments.workbench import Outcome, Workbench, members_record, row


def run_pgp_aggregator(bench: Workbench) -> Outcome:
    cfg = bench.cfg
    exp = cfg.experiment
    split = cfg.split  # experiment.aggregators: checked by its schema (PgpAggregatorConfig)
    run = bench.ensemble()
    ens_cfg, members, scorer = run.config, run.members, run.scorer
    pgp_specs = [m.spec for m in members if m.spec.model == exp.family]
    if not pgp_specs:
        raise ExperimentError(
            f"ensemble {ens_cfg['name']!r} has no {exp.family} member: choose an ensemble "
            "with PGP members (e.g. ensemble=4x_mixed)"
        )
    topk, pooling = bench.sampler(exp.member_method), bench.sampler(exp.ensemble_method)
    rows: list[dict] = []
    notes: list[str] = []
    by_aggregator: dict[str, list[LoadedMember]] = {}
    for aggregator in exp.aggregators:
        redone = []
        for member in (m for m in members if m.spec in pgp_specs):
            proposals, ms = repredict(bench.root, member, aggregator, split, bench.device)
            if aggregator == "kmeans":
                gap = float(np.abs(proposals.traj - member.proposals.traj).max())
                notes.append(
                    f"{member.spec}: k-means re-prediction vs its proposal file, "
                    f"max |diff| {gap:.2e} m"
                )
            one = LoadedMember(member.spec, proposals)
            redone.append(one)
            pooled = bench.pooled([one], scorer)
            for k in exp.ks:
                selection = bench.select(topk, pooled, k)
                rows.append(
                    row(
                        f"{exp.member_method} [{aggregator}]",
                        f"{exp.family} seed={member.spec.seed}",
                        k,
                        scorer.score(selection, k),
                        aggregator=aggregator,
                        seed=member.spec.seed,
                        ms_per_batch=ms,
                    )
                )
        by_aggregator[aggregator] = redone
        rows += seed_summary(rows, aggregator, exp.family, list(exp.ks))
        swapped = [next((r for r in redone if r.spec == m.spec), m) for m in members]
        pooled = bench.pooled(swapped, scorer)
        for k in exp.ks:
            selection = bench.select(pooling, pooled, k)
            rows.append(
                row(
                    f"{exp.ensemble_method} [{exp.family} {aggregator}]",
                    ens_cfg["name"],
                    k,
                    scorer.score(selection, k),
                    aggregator=aggregator,
                    q_risk=bench.risk(selection, pooled),
                )
            )
    results = {
        "name": None,
        "experiment": "pgp_aggregator",
        "split": split,
        "members": members_record(members),
        "rows": rows,
        "notes": notes,
    }
    return Outcome(results, notes=notes)


def seed_summary(rows: list[dict], aggregator: str, family: str, ks: list[int]) -> list[dict]:
    """Mean ± std over the family's seeds of this aggregator's single-member rows."""
    out = []
    for k in ks:
        mine = [
            r for r in rows if r.get("aggregator") == aggregator and "seed" in r and r["k"] == k
        ]
        summary = {"aggregator": aggregator, "seeds": len(mine)}
        for key in ("minADE", "minFDE", "MR", "ms_per_batch"):
            values = np.array([r[key] for r in mine], dtype=float)
            summary[key], summary[f"{key}_std"] = float(values.mean()), float(values.std())
        out.append(row(mine[0]["method"], f"{family} ({len(mine)} seeds)", k, {}, **summary))
    return out


def repredict(
    root: Path, member: LoadedMember, aggregator: str, split: str, device: torch.device
) -> tuple[ProposalSet, float]:
    """The member's proposals of ``split`` predicted again with ``aggregator``, in the
    proposal file's order and seeding, and the median ms per batch."""
    record = read_member(member.spec.directory(root), member.spec)
    config = OmegaConf.load(record.directory / "member.yaml")["config"]
    datamodule = instantiate(config.data)
    if datamodule.cache_hash != member.proposals.meta["data_hash"]:
        raise ExperimentError(
            f"{record.directory}: its data config now gives cache {datamodule.cache_hash}, "
            f"its proposals came from {member.proposals.meta['data_hash']}; retrain it"
        )
    model = get_class(record.target).load_from_checkpoint(
        str(record.checkpoint), map_location=device, weights_only=True, aggregator=aggregator
    )
    model.eval()
    passes, seed = int(config.variant.passes), int(member.spec.seed)
    tokens, trajs, probs, seconds = [], [], [], []
    batches = datamodule.predict_dataloader(split)
    for batch in progress_bar(batches, desc=f"{member.spec} {aggregator}", leave=False):
        started = time.perf_counter()
        traj, prob = member_proposals(model, batch.to(device), passes, seed)
        seconds.append(time.perf_counter() - started)
        trajs.append(traj.cpu().numpy())
        probs.append(prob.cpu().numpy())
        tokens.extend(batch.tokens)
    if tokens != member.proposals.tokens:
        raise ExperimentError(
            f"{record.directory}: re-predicted {split} came out in another order than its "
            "proposal file; retrain the member"
        )
    meta = {**member.proposals.meta, "aggregator": aggregator}
    proposals = replace(
        member.proposals,
        traj=np.concatenate(trajs),
        prob=np.concatenate(probs),
        meta=meta,
        path=None,
    )
    return proposals, float(np.median(seconds) * 1000)
