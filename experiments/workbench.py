"""What the experiments of one evaluate run share: loaded members and targets, pooling,
sampler runs over every k, and the pieces of a results row."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf

import sampling
from common.errors import EnsembleError, MemberMismatchError, MissingMemberError
from data.cache.format import cache_key
from data.config import SampleSettings
from data.devkit import check_dataroot
from data.split_targets import split_targets
from data.targets import Targets, load_targets
from ensemble.members import LoadedMember, MemberSpec, load_members
from ensemble.pool import PooledSet, pool
from ensemble.prediction_files import PredictionFile, read_prediction_file
from ensemble.proposals import check_tokens
from ensemble.submissions import (
    Entry,
    SubmissionSpec,
    check_global_coordinates,
    check_split_tokens,
    entry_weights,
    kept_tokens,
    resolve_ensemble,
    restrict,
    submission_member,
)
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
    # missing=skip: per split, the split tokens the last loaded prediction files lacked
    dropped: dict[str, int] = field(default_factory=dict, init=False)
    split_size: dict[str, int] = field(default_factory=dict, init=False)
    notes: list[str] = field(default_factory=list, init=False)  # how targets were found
    _targets: dict[tuple[str, str], Targets] = field(default_factory=dict, init=False)
    _scorers: dict[tuple, Scorer] = field(default_factory=dict, init=False)
    _members: dict[tuple[MemberSpec, str], LoadedMember] = field(default_factory=dict, init=False)
    _files: dict[tuple[SubmissionSpec, str], PredictionFile] = field(
        default_factory=dict, init=False
    )
    _parsed: dict[Path, PredictionFile] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        self.root = Path(self.cfg.paths.root)
        self.device = pick_device(self.cfg.device)

    # -- inputs ------------------------------------------------------------------
    def members(self, specs: Sequence[Entry], split: str) -> list[LoadedMember]:
        """Checked members of ``split`` in the order of ``specs``: trained members (loaded
        once, re-checked for every combination) and prediction files (read and checked
        against the split once), all on the same tokens: with ``missing=skip`` the tokens
        every file has (``dropped[split]`` says how many the split lost)."""
        if not specs:
            raise EnsembleError("empty ensemble: no members to load")
        trained = [s for s in specs if isinstance(s, MemberSpec)]
        files = [s for s in specs if isinstance(s, SubmissionSpec)]
        loaded: dict[Entry, LoadedMember] = {m.spec: m for m in self._trained(trained, split)}
        if files:
            for spec in files:  # the files' own format first: a bad file builds no targets
                self._parse_for(spec, split)
            if trained:
                data_hash = str(loaded[trained[0]].proposals.meta["data_hash"])
                targets = self.targets(data_hash, split)
            else:  # files alone: the split of data.dataroot
                data_hash, targets = self.data_targets(split)
            read = [self._file(spec, split, targets) for spec in files]
            kept, dropped = kept_tokens(read, targets.tokens, split, self.cfg.missing)
            self.dropped[split], self.split_size[split] = dropped, len(targets.tokens)
            if dropped:
                loaded = {spec: restrict(member, kept) for spec, member in loaded.items()}
            for spec, file in zip(files, read):
                loaded[spec] = submission_member(spec, file, kept, split, data_hash)
        return [loaded[s] for s in specs]

    def _trained(self, specs: list[MemberSpec], split: str) -> list[LoadedMember]:
        if not specs:
            return []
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

    def _parse(self, path: Path) -> PredictionFile:
        if path not in self._parsed:
            self._parsed[path] = read_prediction_file(path)
        return self._parsed[path]

    def _parse_for(self, spec: SubmissionSpec, split: str) -> PredictionFile:
        """``spec``'s file for ``split``; a missing file of the tuning split says why it is
        read and how to do without it."""
        try:
            return self._parse(spec.file(split))
        except MissingMemberError:
            if split == self.cfg.split:
                raise
            raise MissingMemberError(
                f"prediction file {spec.file(split)} ({spec.name} on {split}) is missing: "
                f"NMS+KMeans thresholds and member weights are tuned on tune_split={split}, "
                "so every member needs that split too: write the file (a '{split}' in the "
                "entry's path names it), or set nms_threshold=<metres> member_weights.fit=false"
            ) from None

    def _file(self, spec: SubmissionSpec, split: str, targets: Targets) -> PredictionFile:
        """``spec``'s file for ``split``, checked against the split's targets (once)."""
        key = (spec, split)
        if key not in self._files:
            file = self._parse_for(spec, split)
            check_split_tokens(file, targets.tokens, split)
            check_global_coordinates(file, targets.pose[:, :2], targets.tokens)
            self._files[key] = file
        return self._files[key]

    def targets(self, data_hash: str, split: str) -> Targets:
        key = (data_hash, split)
        if key not in self._targets:
            self._targets[key] = load_targets(self.root, data_hash, split)
        return self._targets[key]

    def data_targets(self, split: str) -> tuple[str, Targets]:
        """The data cache key of ``cfg.data`` and its split's targets (data.split_targets:
        preprocessing's targets file, else the targets alone read through the devkit)."""
        data = self.cfg.data
        settings = SampleSettings(**OmegaConf.to_container(data.sample, resolve=True))
        dataroot = Path(data.dataroot).expanduser()
        check_dataroot(dataroot, data.version)  # the one line of a missing dataroot
        key = cache_key(dataroot, data.version, settings, data.shard_size)
        if (key, split) not in self._targets:
            key_dir = Path(data.cache_root).expanduser() / key
            targets, how = split_targets(dataroot, data.version, split, key_dir)
            self._targets[(key, split)] = targets
            self.notes.append(
                {
                    "cache": f"{split} targets of {dataroot} from its data cache {targets.path}",
                    "reused": f"{split} targets of {dataroot} from {targets.path} (read through "
                    "the devkit by an earlier run)",
                    "built": f"{split} targets of {dataroot} read through the devkit into "
                    f"{targets.path} (no data cache of that split yet; the next run reuses it)",
                }[how]
            )
        return key, self._targets[(key, split)]

    def scorer(self, members: list[LoadedMember], split: str, all_metrics: bool = True) -> Scorer:
        """The split's scorer on the members' tokens (all of the split's, or with
        missing=skip those every prediction file has); ``all_metrics=False`` leaves out the
        off-road rate (the devkit's spline resampling of every mode is most of a table's
        time) and true_*."""
        data_hash = str(members[0].proposals.meta["data_hash"])
        targets = self.targets(data_hash, split)
        tokens = members[0].proposals.tokens
        subset = None if tokens == targets.tokens else tuple(tokens)
        key = (data_hash, split, all_metrics, subset)
        if key not in self._scorers:
            if subset is not None:
                where = {t: i for i, t in enumerate(targets.tokens)}
                targets = targets.subset(np.array([where[t] for t in tokens]))
            self._scorers[key] = Scorer(
                targets,
                self.device,
                offroad=self.cfg.offroad and all_metrics,
                miss_threshold=self.cfg.miss_threshold,
                true_errors=all_metrics,
            )
        return self._scorers[key]

    def ensemble(self) -> EnsembleRun:
        """``cfg.ensemble`` on ``cfg.split``: its config dict, members (trained ones, then
        prediction files), scorer and pool."""
        config = OmegaConf.to_container(self.cfg.ensemble, resolve=True)
        members = self.members(resolve_ensemble(config, self.root), self.cfg.split)
        scorer = self.scorer(members, self.cfg.split)
        return EnsembleRun(config, members, scorer, self.pooled(members, scorer))

    def pooled(self, members: list[LoadedMember], scorer: Scorer, member_weights=None) -> PooledSet:
        """Pooled proposals, target-centred, on the device; without ``member_weights`` each
        prediction file weighs its entry's ``weight`` against a trained member's 1."""
        if member_weights is None and any(isinstance(m.spec, SubmissionSpec) for m in members):
            member_weights = entry_weights([m.spec for m in members])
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

    def dropped_note(self, split: str) -> str | None:
        """The line that says how many ``split`` tokens missing=skip dropped (None: none)."""
        dropped = self.dropped.get(split, 0)
        if not dropped:
            return None
        return (
            f"missing=skip: {dropped} of the {self.split_size[split]} {split} tokens dropped "
            f"(missing from some prediction file); evaluated on the "
            f"{self.split_size[split] - dropped} every file has"
        )


def row(method: str, ensemble: str, k: int, scores: Mapping, **extra) -> dict:
    return {"method": method, "ensemble": ensemble, "k": int(k), **dict(scores), **extra}


def own_modes(member: LoadedMember, scorer: Scorer) -> Selection:
    """A one-pass member's modes as one list (target-centred, on the scorer's device): what
    the devkit scores of a prediction file (its first k by probability)."""
    # float64 (as a file is read): its metrics equal the devkit's on the file to 1e-6
    traj = torch.from_numpy(np.asarray(member.proposals.traj[:, 0], dtype=np.float64))
    prob = torch.from_numpy(np.asarray(member.proposals.prob[:, 0], dtype=np.float64))
    traj = traj.to(scorer.device) - scorer.origin.double()[:, None, None, :]
    return Selection(traj=traj, prob=prob.to(scorer.device))


def own_modes_rows(bench: Workbench, member: LoadedMember, scorer: Scorer, method: str) -> list:
    """A prediction file's rows at every k, named by the file's ``name``: its own modes."""
    selection = own_modes(member, scorer)
    return [row(method, member.spec.family, k, scorer.score(selection, k)) for k in bench.ks]


def members_record(members: list[LoadedMember]) -> list[dict]:
    return [member_record(m) for m in members]


def member_record(member: LoadedMember) -> dict:
    """What results.json says of a member: its folder's names, or a prediction file's."""
    spec, proposals = member.spec, member.proposals
    common = {
        "path": str(proposals.path),
        "passes": proposals.passes,
        "modes": proposals.modes,
        "data_hash": proposals.meta.get("data_hash"),
    }
    if isinstance(spec, SubmissionSpec):
        return {
            "name": spec.name,
            "weight": spec.weight,
            **common,
            "sha256": proposals.meta.get("sha256"),
        }
    return {
        "model": spec.model,
        "variant": spec.variant,
        "seed": spec.seed,
        **common,
        "checkpoint_sha256": proposals.meta.get("checkpoint_sha256"),
    }


@dataclass
class Outcome:
    """What an experiment hands evaluate.py: results.json's content, and writers of the
    figures and the submission into the result folder."""

    results: dict
    figures: Callable[[Path], None] | None = None
    submission: Callable[[Path], None] | None = None
    notes: list[str] = field(default_factory=list)
