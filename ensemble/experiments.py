"""The three evaluations of the paper: Table I, Table II, the proposal sweep (Fig. 2).

Each ``run_*`` takes the resolved evaluate config, reads proposal files and targets
(never a network), and returns a results dict plus a figure writer; evaluate.py
writes them atomically. Shared steps (loading, pooling, running a sampler over
every k) live in ``Workbench``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from tqdm.auto import tqdm

import sampling
from ensemble.errors import EnsembleError, MemberMismatchError
from ensemble.members import (
    LoadedMember,
    MemberSpec,
    available_seeds,
    load_members,
    require_member,
    resolve_members,
)
from ensemble.pool import PooledSet, pool
from ensemble.proposals import check_tokens
from ensemble.samplers import build_sampler, sampler_family
from ensemble.scoring import Scorer, Selection, aggregate_over_seeds
from ensemble.targets import Targets, load_targets
from ensemble.weights import fit_member_weights


def ensemble_names(config_dir: Path) -> list[str]:
    return sorted(p.stem for p in (config_dir / "ensemble").glob("*.yaml"))


def ensemble_config(config_dir: Path, name: str) -> dict:
    path = config_dir / "ensemble" / f"{name}.yaml"
    if not path.is_file():
        raise EnsembleError(
            f"unknown ensemble {name!r} ({path} missing); valid: {', '.join(ensemble_names(config_dir))}"
        )
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@dataclass
class Workbench:
    """Loaded inputs and helpers shared by the experiments of one evaluate run."""

    cfg: Any
    config_dir: Path
    root: Path = field(init=False)
    device: torch.device = field(init=False)
    _targets: dict[tuple[str, str], Targets] = field(default_factory=dict, init=False)
    _scorers: dict[tuple[str, str], Scorer] = field(default_factory=dict, init=False)
    _members: dict[tuple[MemberSpec, str], LoadedMember] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        self.root = Path(self.cfg.paths.root)
        self.device = pick_device(str(self.cfg.device))

    # -- inputs ------------------------------------------------------------------
    def members(self, specs: list[MemberSpec], split: str) -> list[LoadedMember]:
        """Checked members of ``split``: loaded once, then re-checked for every combination."""
        missing = [s for s in specs if (s, split) not in self._members]
        if missing:
            for member in load_members(self.root, missing, split):
                self._members[(member.spec, split)] = member
        loaded = [self._members[(s, split)] for s in specs]
        first = loaded[0]
        for other in loaded[1:]:  # cached members may come from separate load calls
            if other.proposals.meta["data_hash"] != first.proposals.meta["data_hash"]:
                raise MemberMismatchError(
                    f"members {first.spec} and {other.spec} were made from different data "
                    f"caches ({first.proposals.meta['data_hash']} vs "
                    f"{other.proposals.meta['data_hash']}); retrain one on the same data"
                )
        targets = self.targets(str(first.proposals.meta["data_hash"]), split)
        for member in loaded:
            check_tokens(
                member.proposals.tokens,
                targets.tokens,
                str(member.proposals.path),
                f"the targets {targets.path}",
            )
        return loaded

    def targets(self, data_hash: str, split: str) -> Targets:
        key = (data_hash, split)
        if key not in self._targets:
            self._targets[key] = load_targets(self.root, data_hash, split)
        return self._targets[key]

    def scorer(self, members: list[LoadedMember], split: str) -> Scorer:
        data_hash = str(members[0].proposals.meta["data_hash"])
        key = (data_hash, split)
        if key not in self._scorers:
            self._scorers[key] = Scorer(
                self.targets(data_hash, split),
                self.device,
                offroad=bool(self.cfg.offroad),
                miss_threshold=float(self.cfg.miss_threshold),
            )
        return self._scorers[key]

    def pooled(self, members: list[LoadedMember], scorer: Scorer, member_weights=None) -> PooledSet:
        """Pooled proposals, target-centred, on the device."""
        pooled = pool([m.proposals for m in members], member_weights).to(self.device)
        return pooled.shifted(scorer.origin)

    # -- selection ----------------------------------------------------------------
    def select(self, sampler: Callable, pooled: PooledSet, k: int) -> Selection:
        pooled.require_k(k)
        torch.manual_seed(int(self.cfg.seed))
        chosen = sampler(pooled.traj, pooled.weight, k)
        return Selection(chosen.traj, chosen.prob)

    def sampler(self, name: str, **overrides) -> Callable:
        return build_sampler(self.config_dir, name, overrides, seed=int(self.cfg.seed))

    def risk(self, selection: Selection, pooled: PooledSet) -> float:
        """Mean expected ADE risk of a selection under q (what MBRM minimises)."""
        risk = sampling.expected_risk(selection.traj, pooled.traj, pooled.weight, risk="ade")
        return float(torch.as_tensor(risk).double().mean().item())

    @property
    def ks(self) -> list[int]:
        return [int(k) for k in self.cfg.k]


def _row(method: str, ensemble: str, k: int, scores: Mapping, **extra) -> dict:
    return {"method": method, "ensemble": ensemble, "k": int(k), **dict(scores), **extra}


def _members_record(members: list[LoadedMember]) -> list[dict]:
    return [
        {
            "model": m.spec.model,
            "variant": m.spec.variant,
            "seed": m.spec.seed,
            "path": str(m.proposals.path),
            "passes": m.proposals.passes,
            "modes": m.proposals.modes,
            "data_hash": m.proposals.meta.get("data_hash"),
            "checkpoint_sha256": m.proposals.meta.get("checkpoint_sha256"),
        }
        for m in members
    ]


# ---------------------------------------------------------------------------------
# NMS threshold and member weights: tuned on the held-out split (train_val)
# ---------------------------------------------------------------------------------
def tune_nms_thresholds(
    bench: Workbench, specs: list[MemberSpec]
) -> tuple[dict[int, float], dict | None]:
    """Per k, the NMS threshold (metres ADE) with the best minADE_k on the tuning split,
    plus a record of the search (None when the threshold is fixed by the config)."""
    setting = bench.cfg.nms_threshold
    if str(setting) != "auto":
        return {k: float(setting) for k in bench.ks}, None
    split = str(bench.cfg.tune_split)
    members = bench.members(specs, split)
    scorer = bench.scorer(members, split)
    pooled = bench.pooled(members, scorer)
    limit = bench.cfg.tune_max_agents
    if limit is not None and pooled.traj.shape[0] > int(limit):
        # An evenly spaced subsample: the grid costs len(grid) x len(k) sampler runs.
        index = np.linspace(0, pooled.traj.shape[0] - 1, int(limit)).round().astype(int)
        pooled = pooled.subset(index)
        scorer = Scorer(scorer.targets.subset(index), bench.device, offroad=False)
    grid = [float(t) for t in bench.cfg.nms_grid]
    key = str(bench.cfg.nms_threshold_option)
    best: dict[int, float] = {}
    trials = [(k, t) for k in bench.ks for t in grid]
    scores: dict[tuple[int, float], float] = {}
    for k, threshold in tqdm(trials, desc=f"tune nms on {split}", leave=False):
        sampler = bench.sampler("nms_kmeans", **{key: threshold})
        scores[(k, threshold)] = scorer.score(bench.select(sampler, pooled, k), k)["minADE"]
    for k in bench.ks:
        best[k] = min(grid, key=lambda t, k=k: scores[(k, t)])
    record = {
        "split": split,
        "agents": int(pooled.traj.shape[0]),
        "minADE": {f"k={k}": {str(t): scores[(k, t)] for t in grid} for k in bench.ks},
    }
    return best, record


def fitted_member_weights(bench: Workbench, specs: list[MemberSpec]) -> np.ndarray:
    split = str(bench.cfg.tune_split)
    members = bench.members(specs, split)
    targets = bench.scorer(members, split).targets
    return fit_member_weights(
        [m.proposals for m in members],
        targets.gt,
        bandwidth=float(bench.cfg.member_weights.bandwidth),
        prior=float(bench.cfg.member_weights.prior),
    )


# ---------------------------------------------------------------------------------
# Table I
# ---------------------------------------------------------------------------------
@dataclass
class Outcome:
    """What an experiment hands evaluate.py."""

    results: dict
    figures: Callable[[Path], None] | None = None
    submission: Callable[[Path], None] | None = None
    notes: list[str] = field(default_factory=list)


def run_table1(bench: Workbench) -> Outcome:
    cfg = bench.cfg
    ens_cfg = OmegaConf.to_container(cfg.ensemble, resolve=True)
    specs = resolve_members(ens_cfg)
    split = str(cfg.split)
    ens_name = str(ens_cfg["name"])
    members = bench.members(specs, split)
    scorer = bench.scorer(members, split)
    pooled = bench.pooled(members, scorer)
    for k in bench.ks:
        pooled.require_k(k)
    notes: list[str] = []

    thresholds, tuning = (
        tune_nms_thresholds(bench, specs) if "nms_kmeans" in list(cfg.samplers) else ({}, None)
    )
    rows: list[dict] = []
    selections: dict[tuple[str, int], Selection] = {}
    jobs = [(name, k) for name in cfg.samplers for k in bench.ks]
    for name, k in tqdm(jobs, desc=f"samplers on {ens_name}"):
        overrides = (
            {str(cfg.nms_threshold_option): thresholds[k]}
            if sampler_family(bench.config_dir, name) == "nms_kmeans"
            else {}
        )
        sampler = bench.sampler(name, **overrides)
        selection = bench.select(sampler, pooled, k)
        selections[(name, k)] = selection
        extra = {"q_risk": bench.risk(selection, pooled)}
        if overrides:
            extra["nms_threshold"] = thresholds[k]
        rows.append(_row(name, ens_name, k, scorer.score(selection, k), **extra))

    weights_record = None
    if cfg.member_weights.fit:
        weights = fitted_member_weights(bench, specs)
        weights_record = {str(s): float(w) for s, w in zip(specs, weights)}
        fitted = bench.pooled(members, scorer, member_weights=weights)
        method = str(cfg.member_weights.method)
        sampler = bench.sampler(method)
        for k in tqdm(bench.ks, desc="fitted member weights", leave=False):
            selection = bench.select(sampler, fitted, k)
            rows.append(
                _row(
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

    from ensemble.figures import figure1

    def figures(folder: Path) -> None:
        if cfg.figure1.enabled:
            figure1(folder / "fig1.png", pooled, selections, scorer, cfg.figure1)

    results = {
        "name": None,  # filled by evaluate.py
        "experiment": "table1",
        "split": split,
        "members": _members_record(members),
        "rows": rows,
        "nms_threshold": {str(k): v for k, v in thresholds.items()},
        "nms_tuning": tuning,
        "member_weights": weights_record,
        "notes": notes,
    }
    return Outcome(results, figures, submission_writer, notes)


def family_topk_rows(bench: Workbench, specs: list[MemberSpec], split: str) -> list[dict]:
    """Each member family's own Top-k (its own probabilities), mean ± std over its seeds."""
    families: dict[str, list[MemberSpec]] = {}
    for spec in specs:
        families.setdefault(spec.family, []).append(spec)
    sampler = bench.sampler(str(bench.cfg.member_method))
    rows = []
    for family, family_specs in tqdm(families.items(), desc="single members", leave=False):
        for k in bench.ks:
            per_seed = []
            for spec in family_specs:
                members = bench.members([spec], split)
                scorer = bench.scorer(members, split)
                selection = bench.select(sampler, bench.pooled(members, scorer), k)
                per_seed.append(scorer.score(selection, k))
            rows.append(
                _row(
                    str(bench.cfg.member_method),
                    family,
                    k,
                    aggregate_over_seeds(per_seed),
                    seeds=[s.seed for s in family_specs],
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
        rows.append(_row("oracle", "true distribution", k, scorer.score(selection, k)))
    return rows


def submission_rows_and_writer(
    bench: Workbench, pooled: PooledSet, scorer: Scorer, ens_name: str
) -> tuple[list[dict], Callable[[Path], None]]:
    """One ordered list of max(k) modes per agent, scored at every k as the devkit does."""
    cfg = bench.cfg.submission_options
    method = str(cfg.method)
    size = max(bench.ks)
    sampler = bench.sampler(method, **dict(cfg.overrides or {}))
    selection = bench.select(sampler, pooled, size)
    label = f"{method} (submission, one list of {size})"
    rows = [
        _row(label, ens_name, k, scorer.score(selection, k, offroad_over_all=True))
        for k in bench.ks
    ]
    pred_global = scorer.to_global(selection.traj).cpu().numpy()
    prob = selection.prob.cpu().numpy()

    def write(folder: Path) -> None:
        from metrics.submission import write_submission

        write_submission(folder / "submission.json", scorer.targets.tokens, pred_global, prob)

    return rows, write


# ---------------------------------------------------------------------------------
# Table II
# ---------------------------------------------------------------------------------
def run_table2(bench: Workbench) -> Outcome:
    cfg = bench.cfg
    split = str(cfg.split)
    method = str(cfg.experiment.method)
    sampler = bench.sampler(method)
    rows: list[dict] = []
    all_members: dict[MemberSpec, LoadedMember] = {}
    for name in tqdm(list(cfg.experiment.compositions), desc="compositions"):
        specs = resolve_members(ensemble_config(bench.config_dir, str(name)))
        members = bench.members(specs, split)
        all_members.update({m.spec: m for m in members})
        scorer = bench.scorer(members, split)
        pooled = bench.pooled(members, scorer)
        for k in bench.ks:
            selection = bench.select(sampler, pooled, k)
            rows.append(
                _row(
                    method,
                    str(name),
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
        "members": _members_record(list(all_members.values())),
        "rows": rows,
        "notes": [],
    }
    return Outcome(results)


# ---------------------------------------------------------------------------------
# Proposal sweep (Fig. 2)
# ---------------------------------------------------------------------------------
def run_proposal_sweep(bench: Workbench) -> Outcome:
    cfg = bench.cfg
    exp = cfg.experiment
    split = str(cfg.split)
    variant = str(exp.variant)
    families = [str(f) for f in exp.families]
    wanted = int(exp.max_members_per_family)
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

    base_spec = MemberSpec(str(exp.base.model), variant, int(exp.base.seed))
    base_method = str(exp.base.method)
    base_members = bench.members([base_spec], split)
    base_scorer = bench.scorer(base_members, split)
    base_pooled = bench.pooled(base_members, base_scorer)
    base_sampler = bench.sampler(base_method)
    base: dict[int, dict] = {}
    rows: list[dict] = []
    for k in bench.ks:
        base[k] = base_scorer.score(bench.select(base_sampler, base_pooled, k), k)
        rows.append(
            _row(
                base_method,
                f"base: {base_spec}",
                k,
                base[k],
                proposals=base_pooled.num_proposals,
                delta_minADE=0.0,
                delta_minFDE=0.0,
            )
        )

    methods = [str(m) for m in exp.methods]
    samplers = {m: bench.sampler(m) for m in methods}
    all_members: dict[MemberSpec, LoadedMember] = {base_spec: base_members[0]}
    jobs = [(n, m) for n in range(1, usable + 1) for m in methods]
    for n, method in tqdm(jobs, desc="proposal sweep"):
        specs = [MemberSpec(f, variant, s) for s in range(n) for f in families]
        members = bench.members(specs, split)
        all_members.update({m.spec: m for m in members})
        scorer = bench.scorer(members, split)
        pooled = bench.pooled(members, scorer)
        for k in bench.ks:
            scores = scorer.score(bench.select(samplers[method], pooled, k), k)
            rows.append(
                _row(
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

    from ensemble.figures import figure2

    def figures(folder: Path) -> None:
        figure2(
            folder / "fig2.png", rows, methods, bench.ks, base_label=f"{base_spec} {base_method}"
        )

    results = {
        "name": None,
        "experiment": "proposal_sweep",
        "split": split,
        "members": _members_record(list(all_members.values())),
        "rows": rows,
        "members_per_family": usable,
        "requested_members_per_family": wanted,
        "notes": notes,
    }
    return Outcome(results, figures, None, notes)


EXPERIMENTS = {
    "table1": run_table1,
    "table2": run_table2,
    "proposal_sweep": run_proposal_sweep,
}
