"""MBRM inside PGP: the same trained PGP members turn their decoded samples into modes with
k-means (PGP's own aggregator) or with the default MBRM solver (uniform sample weights),
scored one by one with Top-k, then pooled into the ensemble with MBRM on top.

The k-means run re-predicts exactly what train.py wrote (same per-batch seeds); the check
is in the results' ``notes``. Inference time is the median milliseconds per predict batch.

Findings per k: the family alone (mean over its seeds) and pooled, with k-means against
with MBRM; the inference time of each.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from hydra.utils import get_class, instantiate
from omegaconf import OmegaConf

from common.errors import ExperimentError
from common.markdown import mean_std, table
from common.progress import progress_bar
from common.settings import setting
from ensemble.checkpoints import read_member
from ensemble.inference import member_proposals
from ensemble.members import LoadedMember
from ensemble.proposals import ProposalSet
from experiments.config import ExperimentConfig
from experiments.workbench import Outcome, Workbench, members_record, row

METRICS = ("minADE", "minFDE", "MR")


@dataclass
class Schema(ExperimentConfig):
    """PGP's members re-predicted with each of ``aggregators``, alone and pooled."""

    name: str = "pgp_aggregator"
    family: str = "pgp"
    aggregators: list[str] = setting(["kmeans", "mbrm"], choices=("kmeans", "mbrm"), each=True)
    ks: list[int] = setting([5, 10], ge=1, each=True)
    member_method: str = "topk"
    ensemble_method: str = "mbrm"


def samplers(experiment) -> list[str]:
    return [experiment.member_method, experiment.ensemble_method]


def run(bench: Workbench) -> Outcome:
    cfg = bench.cfg
    exp = cfg.experiment
    split = cfg.split  # experiment.aggregators: checked by its schema (PgpAggregatorConfig)
    run = bench.ensemble()
    ens_cfg, members, scorer = run.config, run.members, run.scorer
    pgp_specs = [m.spec for m in members if getattr(m.spec, "model", None) == exp.family]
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
        "ensemble_method": exp.ensemble_method,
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


def findings(results: dict) -> dict:
    rows = results["rows"]
    alone = {(r["aggregator"], r["k"]): r for r in rows if "seeds" in r}
    pooled = {(r["aggregator"], r["k"]): r for r in rows if "seed" not in r and "seeds" not in r}
    pair = ("kmeans", "mbrm")
    out: dict = {"alone": [], "pooled": [], "ms_per_batch": None}
    for k in sorted({r["k"] for r in rows}):
        if all((a, k) in alone for a in pair):
            out["alone"].append(
                {"k": k, **{a: {m: alone[(a, k)][m] for m in METRICS} for a in pair}}
            )
        if all((a, k) in pooled for a in pair):
            minade = {a: pooled[(a, k)]["minADE"] for a in pair}
            out["pooled"].append({"k": k, "ensemble": pooled[(pair[0], k)]["ensemble"], **minade})
    if out["alone"]:
        k = out["alone"][0]["k"]
        out["ms_per_batch"] = {a: alone[(a, k)]["ms_per_batch"] for a in pair}
    return out


def milliseconds(row: dict) -> str:
    if row.get("ms_per_batch") is None:
        return "–"
    std = row.get("ms_per_batch_std")
    return f"{row['ms_per_batch']:.0f}" + (f" ± {std:.0f}" if std is not None else "")


def markdown(results: dict) -> str:
    rows, found = results["rows"], results["findings"]
    ks = sorted({r["k"] for r in rows})
    header = ["Model(s)", "aggregator"] + [f"{m}_{k}" for k in ks for m in METRICS]
    lines = []
    summary = [r for r in rows if "seeds" in r]
    for group in (summary, [r for r in rows if "seed" not in r and "seeds" not in r]):
        by = {(r["ensemble"], r["aggregator"], r["k"]): r for r in group}
        for ens, agg in dict.fromkeys((r["ensemble"], r["aggregator"]) for r in group):
            first = by[(ens, agg, ks[0])]
            name = ens if first.get("seeds") else f"{ens}, {results['ensemble_method']} pooling"
            cells = [mean_std(by[(ens, agg, k)], m) for k in ks for m in METRICS]
            lines.append([name, agg, *cells, milliseconds(first)])
    text = [table([*header, "ms per batch"], lines), ""]
    pooled = {p["k"]: p for p in found["pooled"]}
    for a in found["alone"]:
        k, km, mb = a["k"], a["kmeans"], a["mbrm"]
        parts = [f"minADE_{k} {km['minADE']:.3f} with k-means, {mb['minADE']:.3f} with MBRM"]
        parts += [f"{m}_{k} {km[m]:.3f} vs {mb[m]:.3f}" for m in ("minFDE", "MR")]
        text.append(f"- k = {k}, PGP alone: " + "; ".join(parts) + ".")
        if k in pooled:
            p = pooled[k]
            text.append(
                f"- k = {k}, pooled in {p['ensemble']} with {results['ensemble_method']}: "
                f"minADE_{k} {p['kmeans']:.3f} with k-means PGP members, {p['mbrm']:.3f} with "
                "MBRM ones."
            )
    if found["ms_per_batch"]:
        ms = found["ms_per_batch"]
        text.append(
            f"- Inference per predict batch: {ms['kmeans']:.0f} ms with k-means, "
            f"{ms['mbrm']:.0f} ms with MBRM (median over batches, mean over seeds)."
        )
    return "\n".join(text)
