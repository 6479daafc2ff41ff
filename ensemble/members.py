"""Member discovery: ensemble configs -> member folders -> checked proposal sets.

A member lives at the fixed path ``<root>/members/<model>/<variant>/seed=<s>/``
(written by train.py), so an ensemble config only names (model, variant, seeds).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from common.errors import EnsembleError, MemberMismatchError, MissingMemberError
from common.locks import LOCK_FILE, LockHeldError, holder
from ensemble.proposals import ProposalSet, check_tokens, load_proposals


@dataclass(frozen=True, order=True)
class MemberSpec:
    """One trained member, named the way train.py names it."""

    model: str
    variant: str
    seed: int

    @property
    def family(self) -> str:
        """The per-model row label: the model, plus the variant when it is not deterministic."""
        return self.model if self.variant == "deterministic" else f"{self.model}+{self.variant}"

    def directory(self, root: str | Path) -> Path:
        return Path(root) / "members" / self.model / self.variant / f"seed={self.seed}"

    def proposal_path(self, root: str | Path, split: str) -> Path:
        return self.directory(root) / "proposals" / f"{split}.npz"

    def train_command(self) -> str:
        return f"python train.py model={self.model} variant={self.variant} seed={self.seed}"

    def __str__(self) -> str:
        return f"{self.model}/{self.variant}/seed={self.seed}"


@dataclass
class LoadedMember:
    spec: MemberSpec  # or an ensemble.submissions.SubmissionSpec for a prediction file
    proposals: ProposalSet


def resolve_members(ensemble_cfg: Mapping, files: bool = False) -> list[MemberSpec]:
    """Expand ``members: [{model, variant, seeds}]`` into member specs (validated, in order).
    Prediction-file entries (``{submission: ...}``, ensemble.submissions) are refused unless
    ``files``, which skips them (an ensemble of files only then yields no specs)."""
    name = ensemble_cfg.get("name", "<unnamed>")
    entries = ensemble_cfg.get("members") or []
    specs: list[MemberSpec] = []
    for index, entry in enumerate(entries):
        if "submission" in entry:
            if files:
                continue
            raise EnsembleError(
                f"ensemble {name!r}: members[{index}] is a prediction file "
                f"({entry['submission']}); this command pools trained members only"
            )
        for field in ("model", "seeds"):
            if field not in entry:
                raise EnsembleError(
                    f"ensemble {name!r}: members[{index}] lacks {field!r}; "
                    "write {model: <m>, variant: deterministic, seeds: [0, ...]}"
                )
        seeds = entry["seeds"]
        if isinstance(seeds, int):
            seeds = [seeds]
        for seed in seeds:
            specs.append(
                MemberSpec(
                    str(entry["model"]), str(entry.get("variant", "deterministic")), int(seed)
                )
            )
    if not specs and not (files and entries):
        raise EnsembleError(f"ensemble {name!r} is empty: list at least one member under 'members'")
    duplicates = sorted({str(s) for s in specs if specs.count(s) > 1})
    if duplicates:
        raise EnsembleError(f"ensemble {name!r} names members twice: {duplicates}")
    return specs


def refuse_if_training(directory: Path, spec: MemberSpec | None = None) -> None:
    """A member folder whose lock a train.py run holds is half-written: one line, not a read.
    The check never makes that run wait (common.locks.holder)."""
    training = holder(directory / LOCK_FILE)
    if training is not None:
        name = f"{spec} at {directory}" if spec else str(directory)
        raise LockHeldError(
            f"member {name} is being trained by {training} (its folder is not complete): "
            "wait for that run to finish, then run this again"
        )


def require_member(root: str | Path, spec: MemberSpec, split: str) -> Path:
    """The member's proposal file for ``split``; a missing one names the command that makes it."""
    directory = spec.directory(root)
    if not directory.is_dir():
        raise MissingMemberError(f"member {directory} is missing: run `{spec.train_command()}`")
    refuse_if_training(directory, spec)
    path = spec.proposal_path(root, split)
    if not path.is_file():
        raise MissingMemberError(
            f"member {directory} has no {split} proposals ({path}): run `{spec.train_command()}` "
            "(it resumes and writes the proposal files)"
        )
    return path


def load_members(
    root: str | Path,
    specs: Iterable[MemberSpec],
    split: str,
    expected_tokens: list[str] | None = None,
) -> list[LoadedMember]:
    """Load every member's proposals and check they agree on tokens and data hash."""
    specs = list(specs)
    if not specs:
        raise EnsembleError("empty ensemble: no members to load")
    # Check presence of all members first so the user sees the first missing one at once.
    paths = [require_member(root, spec, split) for spec in specs]
    loaded: list[LoadedMember] = []
    for spec, path in zip(specs, paths):
        proposals = load_proposals(path)
        _check_meta(spec, proposals, split)
        if loaded:
            first = loaded[0]
            if proposals.meta["data_hash"] != first.proposals.meta["data_hash"]:
                raise MemberMismatchError(
                    f"members {first.spec} and {spec} were made from different data caches "
                    f"({first.proposals.meta['data_hash']} vs {proposals.meta['data_hash']}); "
                    f"re-run `{spec.train_command()}` on the same data"
                )
            check_tokens(
                proposals.tokens, first.proposals.tokens, str(path), f"member {first.spec}"
            )
        elif expected_tokens is not None:
            check_tokens(proposals.tokens, list(expected_tokens), str(path), "the split's targets")
        loaded.append(LoadedMember(spec, proposals))
    return loaded


def _check_meta(spec: MemberSpec, proposals: ProposalSet, split: str) -> None:
    meta = proposals.meta
    if meta.get("split") != split:
        raise MemberMismatchError(
            f"{proposals.path}: meta.split is {meta.get('split')!r}, expected {split!r}"
        )
    if meta.get("model") != spec.model or int(meta.get("seed", -1)) != spec.seed:
        raise MemberMismatchError(
            f"{proposals.path}: meta names model={meta.get('model')} seed={meta.get('seed')}, "
            f"but the file sits in {spec}'s folder"
        )


def available_seeds(root: str | Path, model: str, variant: str, split: str) -> list[int]:
    """Seeds of (model, variant) whose ``split`` proposal file exists, ascending."""
    base = Path(root) / "members" / model / variant
    seeds = []
    if base.is_dir():
        for child in base.glob("seed=*"):
            try:
                seed = int(child.name.split("=", 1)[1])
            except ValueError:
                continue
            if (child / "proposals" / f"{split}.npz").is_file():
                seeds.append(seed)
    return sorted(seeds)
