"""What the experiments of one evaluate run share: loaded members and targets, pooling,
sampler runs over every k, and the pieces of a results row."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf

import sampling
from data.targets import Targets, load_targets
from ensemble.errors import MemberMismatchError
from ensemble.members import LoadedMember, MemberSpec, load_members, resolve_members
from ensemble.pool import PooledSet, pool
from ensemble.proposals import check_tokens
from experiments.samplers import build_sampler
from experiments.scoring import Scorer
from sampling import Selection


@dataclass
class EnsembleRun:
    """One configured ensemble, loaded: what most experiments start from."""

    config: dict
    members: list[LoadedMember]
    scorer: Scorer
    pooled: PooledSet

    @property
    def name(self) -> str:
        return str(self.config["name"])


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@dataclass
class Workbench:
    """Loaded inputs and helpers shared by the experiments of one evaluate run."""

    cfg: Any
    root: Path = field(init=False)
    device: torch.device = field(init=False)
    _targets: dict[tuple[str, str], Targets] = field(default_factory=dict, init=False)
    _scorers: dict[tuple[str, str, bool], Scorer] = field(default_factory=dict, init=False)
    _members: dict[tuple[MemberSpec, str], LoadedMember] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        self.root = Path(self.cfg.paths.root)
        self.device = pick_device(self.cfg.device)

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

    def scorer(self, members: list[LoadedMember], split: str, all_metrics: bool = True) -> Scorer:
        """The split's scorer; ``all_metrics=False`` leaves out the off-road rate (the
        devkit's spline resampling of every mode is most of a table's time) and true_*."""
        data_hash = str(members[0].proposals.meta["data_hash"])
        key = (data_hash, split, all_metrics)
        if key not in self._scorers:
            self._scorers[key] = Scorer(
                self.targets(data_hash, split),
                self.device,
                offroad=self.cfg.offroad and all_metrics,
                miss_threshold=self.cfg.miss_threshold,
                true_errors=all_metrics,
            )
        return self._scorers[key]

    def ensemble(self) -> EnsembleRun:
        """``cfg.ensemble`` on ``cfg.split``: its config dict, members, scorer and pool."""
        config = OmegaConf.to_container(self.cfg.ensemble, resolve=True)
        members = self.members(resolve_members(config), self.cfg.split)
        scorer = self.scorer(members, self.cfg.split)
        return EnsembleRun(config, members, scorer, self.pooled(members, scorer))

    def pooled(self, members: list[LoadedMember], scorer: Scorer, member_weights=None) -> PooledSet:
        """Pooled proposals, target-centred, on the device."""
        pooled = pool([m.proposals for m in members], member_weights).to(self.device)
        return pooled.shifted(scorer.origin)

    # -- selection ----------------------------------------------------------------
    def select(self, sampler: Callable, pooled: PooledSet, k: int) -> Selection:
        """``sampler``'s k of ``pooled``, after evaluate's seed (random samplers repeat)."""
        pooled.require_k(k)
        torch.manual_seed(self.cfg.seed)
        return sampler(pooled.traj, pooled.weight, k)

    def sampler(self, name: str, **overrides) -> Callable:
        return build_sampler(name, overrides, seed=self.cfg.seed)

    def risk(self, selection: Selection, pooled: PooledSet) -> float:
        """Mean expected ADE risk of a selection under q (what MBRM minimises)."""
        risk = sampling.expected_risk(selection.traj, pooled.traj, pooled.weight, risk="ade")
        return float(torch.as_tensor(risk).double().mean().item())

    @property
    def ks(self) -> list[int]:
        return list(self.cfg.k)


def row(method: str, ensemble: str, k: int, scores: Mapping, **extra) -> dict:
    return {"method": method, "ensemble": ensemble, "k": int(k), **dict(scores), **extra}


def members_record(members: list[LoadedMember]) -> list[dict]:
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


@dataclass
class Outcome:
    """What an experiment hands evaluate.py: results.json's content, and writers of the
    figures and the submission into the result folder."""

    results: dict
    figures: Callable[[Path], None] | None = None
    submission: Callable[[Path], None] | None = None
    notes: list[str] = field(default_factory=list)
