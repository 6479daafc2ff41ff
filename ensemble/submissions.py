"""Prediction files as ensemble members: any predictor's forecasts, pooled like ours.

An ensemble config may list, beside trained members, a file in the nuScenes
prediction-challenge format (``ensemble.prediction_files``)::

    members:
      - {model: pgp, variant: deterministic, seeds: [0, 1, 2, 3]}
      - {submission: "devkit/{split}/cv_preds.json", name: devkit_cv, weight: 1.0}

A relative ``submission`` path is read under ``paths.root``; ``{split}`` in it stands for the
split evaluated (a file predicts one split: val for the tables, train_val where member
weights or NMS thresholds are tuned). ``weight`` is the member weight relative to a trained
member's 1 (the pool normalises: w_m = weight_m / sum; ``entry_weights``). A file becomes a
``LoadedMember`` in the form trained members' proposal files take in memory: a
``ProposalSet`` with P = 1 pass, its modes as the N proposals, global coordinates, rows in
the split's order (the split's targets file); ``pool`` then treats it like any member.

Checked against the split (one ``PredictionFileError`` line each, nothing written): a token
twice, a token not in the split, coordinates that look local (agent frame), and a token of
the split missing from a file. ``missing="skip"`` instead evaluates on the tokens every file
has and reports how many were dropped (``kept_tokens``).

For callers: ``resolve_ensemble(cfg, root)`` (trained specs, then file specs),
``file_specs(paths, root)`` (a pool of files alone), ``load_submissions(specs, tokens, origin,
split, missing)`` -> ``SubmissionPool`` (members, kept tokens, their split positions, the
dropped count, ``pooled()``), ``restrict(member, tokens)`` (a trained member on kept tokens).

``python -m ensemble.submissions --targets <root>/cache/<hash>/<split>/targets.npz FILE...``
checks files against a split's targets and prints what would be pooled.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import EnsembleError, PredictionFileError
from ensemble.members import LoadedMember, MemberSpec, resolve_members
from ensemble.prediction_files import PredictionFile, read_prediction_file
from ensemble.proposals import ProposalSet

MISSING_CHOICES = ("error", "skip")
# A first step (0.5 s ahead) this far from the agent's current position would mean 144 km/h:
# when it is so for most agents, the file holds agent-frame (local) coordinates.
LOCAL_FIRST_STEP_M = 20.0
ENTRY_KEYS = ("submission", "name", "weight")


@dataclass(frozen=True)
class SubmissionSpec:
    """One prediction file named by an ensemble config."""

    path: Path
    name: str
    weight: float = 1.0

    @property
    def family(self) -> str:
        """Its row label beside the trained families (a file is its own family)."""
        return self.name

    def file(self, split: str) -> Path:
        """The file for ``split``: ``{split}`` in the path is replaced by the split's name
        (one file per split, e.g. devkit/{split}/cv_preds.json)."""
        return Path(str(self.path).replace("{split}", split))

    def __str__(self) -> str:
        return f"{self.name} ({self.path})"


Entry = MemberSpec | SubmissionSpec


def is_submission_entry(entry: Mapping) -> bool:
    return "submission" in entry


def submission_spec(entry: Mapping, root: str | Path, where: str) -> SubmissionSpec:
    """``{submission, name, weight}`` -> a spec (path under ``root`` unless absolute)."""
    unknown = sorted(set(entry) - set(ENTRY_KEYS))
    if unknown:
        raise EnsembleError(
            f"{where}: unknown key(s) {unknown}; a prediction-file member is "
            "{submission: path/to/preds.json, name: <label>, weight: 1.0}"
        )
    raw = entry["submission"]
    if not isinstance(raw, str) or not raw:
        raise EnsembleError(f"{where}: submission must be a file path, got {raw!r}")
    path = Path(raw).expanduser()
    path = path if path.is_absolute() else Path(root) / path
    name = entry.get("name", path.stem)
    if not isinstance(name, str) or not name.strip():
        raise EnsembleError(f"{where}: name must be a non-empty label, got {name!r}")
    weight = entry.get("weight", 1.0)
    if isinstance(weight, bool) or not isinstance(weight, int | float) or not math.isfinite(weight):
        raise EnsembleError(f"{where}: weight must be a number > 0, got {weight!r}")
    if weight <= 0:
        raise EnsembleError(f"{where}: weight {weight} must be > 0 (drop the entry instead)")
    return SubmissionSpec(path, name, float(weight))


def resolve_ensemble(ensemble_cfg: Mapping, root: str | Path) -> list[Entry]:
    """Every member of an ensemble config: the trained ones as ``resolve_members`` expands
    them (in config order), then the prediction files (in config order) as specs."""
    name = ensemble_cfg.get("name", "<unnamed>")
    trained = resolve_members(ensemble_cfg, files=True)
    files = [
        submission_spec(entry, root, f"ensemble {name!r}: members[{index}]")
        for index, entry in enumerate(ensemble_cfg.get("members") or [])
        if is_submission_entry(entry)
    ]
    if not trained and not files:
        raise EnsembleError(f"ensemble {name!r} is empty: list at least one member under 'members'")
    families = {s.family for s in trained}
    for spec in files:
        if spec.name in families:
            raise EnsembleError(
                f"ensemble {name!r}: prediction file name {spec.name!r} is also a trained "
                "family of the ensemble; choose another name"
            )
    for attribute in ("name", "path"):
        values = [getattr(s, attribute) for s in files]
        twice = sorted({str(v) for v in values if values.count(v) > 1})
        if twice:
            raise EnsembleError(
                f"ensemble {name!r} names prediction file {attribute}s twice: {twice}"
            )
    return [*trained, *files]


def file_specs(paths: Sequence[str | Path], root: str | Path) -> list[SubmissionSpec]:
    """Specs of a plain list of files (a pool of files alone), weight 1 each, named by their
    stems (by parent/stem where stems repeat); a relative path is under ``root``."""
    specs = [
        submission_spec({"submission": str(p)}, root, f"pool[{i}]") for i, p in enumerate(paths)
    ]
    if not specs:
        raise EnsembleError("the pool names no prediction files: give at least one")
    stems = [s.name for s in specs]
    specs = [
        SubmissionSpec(
            s.path, f"{s.path.parent.name}/{s.name}" if stems.count(s.name) > 1 else s.name
        )
        for s in specs
    ]
    paths_seen = [s.path for s in specs]
    twice = sorted({str(p) for p in paths_seen if paths_seen.count(p) > 1})
    if twice:
        raise EnsembleError(f"the pool names prediction files twice: {twice}")
    return specs


def entry_weights(specs: Sequence[Entry]) -> np.ndarray:
    """Member weights for ``pool``: 1 per trained member, ``weight`` per file, normalised
    (all ones give the uniform 1 / M of trained-only ensembles)."""
    raw = np.array([s.weight if isinstance(s, SubmissionSpec) else 1.0 for s in specs])
    return raw / raw.sum()


# -- against the split ------------------------------------------------------------------
def check_split_tokens(file: PredictionFile, split_tokens: Sequence[str], split: str) -> None:
    """Refuse a token twice and a token the split does not have."""
    seen: dict[str, int] = {}
    for index, token in enumerate(file.tokens):
        if token in seen:
            raise PredictionFileError(
                f"{file.path}: token {token!r} appears twice (records {seen[token]} and "
                f"{index}); keep one prediction per target"
            )
        seen[token] = index
    wanted = set(split_tokens)
    extra = [(i, t) for i, t in enumerate(file.tokens) if t not in wanted]
    if extra:
        index, token = extra[0]
        raise PredictionFileError(
            f"{file.path}: {len(extra)} token(s) not in the {split} split, first {token!r} "
            f"(record {index}); predict the {split} split's targets only (the devkit's "
            "get_prediction_challenge_split)"
        )


def check_global_coordinates(
    file: PredictionFile, origin: np.ndarray, split_tokens: Sequence[str]
) -> None:
    """Refuse a file whose most probable modes start, for most agents, tens of metres from
    the agent's current position ``origin [A, 2]`` (rows in ``split_tokens`` order)."""
    where = {t: i for i, t in enumerate(split_tokens)}
    rows = np.array([where[t] for t in file.tokens])
    check_first_steps(file.path, first_steps(file.traj, file.prob), origin[rows])


def first_steps(traj: np.ndarray, prob: np.ndarray) -> np.ndarray:
    """The first step [A, 2] of each agent's most probable mode (traj [A, K, T, 2])."""
    return traj[np.arange(len(traj)), prob.argmax(axis=1), 0]


def check_first_steps(path: Path, first: np.ndarray, origin: np.ndarray) -> None:
    """Refuse local coordinates: ``first [A, 2]`` (most probable modes' first steps) tens of
    metres, for most agents, from their current positions ``origin [A, 2]``."""
    from_agent = float(np.median(np.linalg.norm(first - origin, axis=-1)))
    if from_agent > LOCAL_FIRST_STEP_M:
        from_zero = float(np.median(np.linalg.norm(first, axis=-1)))
        raise PredictionFileError(
            f"{path}: coordinates look local, not global: for most agents the first "
            f"predicted step is tens of metres or more from the agent's current position "
            f"(median {from_agent:.1f} m; {from_zero:.1f} m from (0, 0)); write global x, y: "
            "convert agent-frame modes with the devkit's "
            "nuscenes.prediction.helper.convert_local_coords_to_global"
        )


def kept_tokens(
    files: Sequence[PredictionFile], split_tokens: Sequence[str], split: str, missing: str
) -> tuple[list[str], int]:
    """The split's tokens (in its order) to evaluate on, and how many were dropped: with
    ``missing="error"`` every token must be in every file; ``"skip"`` keeps those every file
    has (an empty intersection is an error)."""
    if missing not in MISSING_CHOICES:
        raise EnsembleError(f"missing={missing!r}: use one of {', '.join(MISSING_CHOICES)}")
    have = [set(f.tokens) for f in files]
    kept = [t for t in split_tokens if all(t in h for h in have)]
    if len(kept) == len(split_tokens):
        return kept, 0
    if missing == "error":
        file = next(f for f, h in zip(files, have) if len(h) < len(split_tokens))
        absent = [t for t in split_tokens if t not in set(file.tokens)]
        raise PredictionFileError(
            f"{file.path}: {len(absent)} of the {len(split_tokens)} {split} tokens are missing, "
            f"first {absent[0]!r}; predict every target of the split, or set missing=skip to "
            "evaluate on the tokens every file has"
        )
    if not kept:
        raise PredictionFileError(
            f"missing=skip: no {split} token is in every prediction file "
            f"({', '.join(str(f.path) for f in files)}); the files predict different targets"
        )
    return kept, len(split_tokens) - len(kept)


def submission_member(
    spec: SubmissionSpec,
    file: PredictionFile,
    tokens: Sequence[str],
    split: str,
    data_hash: str | None = None,
) -> LoadedMember:
    """The member of ``file`` on ``tokens`` (split order): traj [A, 1, K, T, 2] global,
    float64 as read (pooling casts to float32 like every member), prob [A, 1, K]."""
    where = {t: i for i, t in enumerate(file.tokens)}
    rows = np.array([where[t] for t in tokens])
    meta = {
        "submission": str(file.path),
        "name": spec.name,
        "weight": spec.weight,
        "sha256": file.sha256,
        "passes": 1,
        "modes": file.max_modes,
        "split": split,
        "data_hash": data_hash,
    }
    proposals = ProposalSet(
        tokens=list(tokens),
        traj=file.traj[rows][:, None],
        prob=file.prob[rows][:, None],
        meta=meta,
        path=file.path,
    )
    return LoadedMember(spec, proposals)


@dataclass
class SubmissionPool:
    """Prediction files loaded for one split: members on the kept tokens."""

    members: list[LoadedMember]
    tokens: list[str]  # kept, in the split's order
    index: np.ndarray  # [A] positions of the kept tokens in the split (Targets.subset)
    dropped: int  # split tokens some file lacks (missing="skip"); 0 otherwise
    split: str

    def summary(self) -> str:
        total = len(self.tokens) + self.dropped
        line = f"{len(self.members)} prediction file(s) on {len(self.tokens)} of {total} {self.split} tokens"
        return line + (f"; {self.dropped} dropped (missing from some file)" if self.dropped else "")

    def pooled(self, member_weights: Sequence[float] | None = None):
        """The pooled set (global coordinates, as ``pool`` gives for proposal files);
        default weights from the specs (``entry_weights``)."""
        from ensemble.pool import pool  # torch: only when pooling

        weights = (
            entry_weights([m.spec for m in self.members])
            if member_weights is None
            else member_weights
        )
        return pool([m.proposals for m in self.members], weights)


def load_submissions(
    specs: Sequence[SubmissionSpec],
    split_tokens: Sequence[str],
    origin: np.ndarray,
    split: str,
    missing: str = "error",
    data_hash: str | None = None,
) -> SubmissionPool:
    """Read and check every file against the split (its tokens in order and the agents'
    current positions ``origin [A, 2]``), then build their members on the kept tokens."""
    split_tokens = [str(t) for t in split_tokens]
    origin = np.asarray(origin, dtype=np.float64)[:, :2]
    if origin.shape[0] != len(split_tokens):
        raise EnsembleError(f"origin has {origin.shape[0]} rows for {len(split_tokens)} tokens")
    if missing not in MISSING_CHOICES:
        raise EnsembleError(f"missing={missing!r}: use one of {', '.join(MISSING_CHOICES)}")
    files = []
    for spec in specs:
        file = read_prediction_file(spec.file(split))
        check_split_tokens(file, split_tokens, split)
        check_global_coordinates(file, origin, split_tokens)
        files.append(file)
    if not files:
        raise EnsembleError("no prediction files to load")
    kept, dropped = kept_tokens(files, split_tokens, split, missing)
    where = {t: i for i, t in enumerate(split_tokens)}
    members = [submission_member(s, f, kept, split, data_hash) for s, f in zip(specs, files)]
    return SubmissionPool(members, kept, np.array([where[t] for t in kept]), dropped, split)


def restrict(member: LoadedMember, tokens: Sequence[str]) -> LoadedMember:
    """A (trained) member on a subset of its tokens, e.g. the kept ones of missing=skip."""
    where = {t: i for i, t in enumerate(member.proposals.tokens)}
    rows = np.array([where[t] for t in tokens])
    p = member.proposals
    return LoadedMember(
        member.spec, ProposalSet(list(tokens), p.traj[rows], p.prob[rows], p.meta, p.path)
    )


# -- command line ---------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    from common.entry import one_line_errors
    from data.targets import load_targets

    parser = argparse.ArgumentParser(
        prog="python -m ensemble.submissions",
        description="Check prediction files (nuScenes challenge format) against a split.",
    )
    parser.add_argument("files", nargs="+", type=Path, help="prediction JSON files")
    parser.add_argument(
        "--targets",
        type=Path,
        required=True,
        help="the split's targets file, <root>/cache/<data hash>/<split>/targets.npz",
    )
    parser.add_argument("--missing", choices=MISSING_CHOICES, default="error")
    args = parser.parse_args(argv)
    with one_line_errors(parser.prog):
        path = args.targets
        if path.name != "targets.npz" or len(path.parents) < 4:
            raise EnsembleError(
                f"--targets {path}: give a split's targets file, "
                "<root>/cache/<data hash>/<split>/targets.npz"
            )
        split, data_hash = path.parent.name, path.parents[1].name
        targets = load_targets(path.parents[3], data_hash, split)
        specs = [SubmissionSpec(p, p.stem) for p in args.files]
        loaded = load_submissions(
            specs, targets.tokens, targets.pose, split, args.missing, data_hash
        )
        for member in loaded.members:
            meta = member.proposals.meta
            print(f"{member.spec}: {meta['modes']} modes, sha256 {meta['sha256'][:12]}")
        print(loaded.summary())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
