"""A trained member as the in-memory predictor loads it: ``member.yaml`` and its best checkpoint,
checked before anything is loaded (complete, not stale, from the expected data)."""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

import yaml

from common.errors import MemberMismatchError, MissingMemberError
from data.cache.format import sha256_file
from ensemble.members import MemberSpec, refuse_if_training

MEMBER_FILE = "member.yaml"
BEST = Path("checkpoints") / "best.ckpt"


@dataclass(frozen=True)
class MemberCheckpoint:
    """What member.yaml says about a member, and where its weights are."""

    spec: MemberSpec
    directory: Path
    target: str  # the LightningModule class (member.class in member.yaml)
    passes: int  # forward passes at prediction (MC dropout: P > 1)
    modes: int | None  # proposals per pass (None: the config does not say)
    data_hash: str
    checkpoint_sha256: str

    @property
    def checkpoint(self) -> Path:
        return self.directory / BEST

    @property
    def proposals(self) -> int | None:
        return None if self.modes is None else self.passes * self.modes


def read_member(directory: str | Path, spec: MemberSpec | None = None) -> MemberCheckpoint:
    """The checked record of the member at ``directory``; one line when it is missing,
    incomplete or stale (its best.ckpt is not the one member.yaml was written for)."""
    directory = Path(directory)
    command = f"run `{spec.train_command()}`" if spec else "train it with train.py"
    if not directory.is_dir():
        raise MissingMemberError(f"member {directory} is missing: {command}")
    refuse_if_training(directory, spec)
    path = directory / MEMBER_FILE
    if not path.is_file():
        raise MissingMemberError(
            f"member {directory} is incomplete (no {MEMBER_FILE}): {command} (it resumes)"
        )
    try:
        record = yaml.safe_load(path.read_text()) or {}
        member, config = record["member"], record["config"]
        found = MemberSpec(str(member["model"]), str(member["variant"]), int(member["seed"]))
        module = config["model"]["module"]
        # The class train.py built (a family's build() picks it by decoder); older member
        # files name only the config's target, which was the class itself.
        target = str(member.get("class") or module["_target_"])
        passes = int(config["variant"]["passes"])
        options = module.get(member.get("decoder") or "", module)  # the decoder's block
        modes = options.get("num_modes", module.get("num_modes"))
        data_hash, sha = str(record["data_hash"]), str(record["checkpoint_sha256"])
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as error:
        raise MissingMemberError(
            f"{path} is not a member file train.py wrote ({type(error).__name__}: {error}); "
            f"retrain the member with force=true"
        ) from None
    if spec is not None and found != spec:
        raise MemberMismatchError(f"{path} describes {found}, but it sits in {spec}'s folder")
    if not defined(target):  # e.g. trained before models/ held one package per family
        decoder = member.get("decoder")
        retrain = found.train_command() + (f" model.decoder={decoder}" if decoder == "path" else "")
        raise MissingMemberError(
            f"{path} names the member class {target}, which this code no longer has: retrain "
            f"the member (`{retrain} force=true`)"
        )
    best = directory / BEST
    if not best.is_file():
        raise MissingMemberError(f"member {directory} has no {BEST}: {command} (force=true)")
    if sha256_file(best) != sha:
        raise MemberMismatchError(
            f"{best} is not the checkpoint {path} was written for (sha256 differs): the member "
            f"is stale; retrain it (`python train.py model={found.model} variant={found.variant} "
            f"seed={found.seed} force=true`)"
        )
    return MemberCheckpoint(
        found, directory, target, passes, None if modes is None else int(modes), data_hash, sha
    )


def defined(target: str) -> bool:
    """Whether ``target`` (module.Class) names a class this code defines."""
    module, _, name = target.rpartition(".")
    try:
        return hasattr(importlib.import_module(module), name)
    except ModuleNotFoundError as error:
        if error.name and f"{module}.".startswith(f"{error.name}."):
            return False  # the module itself (or a package above it) is gone
        raise
