"""The proposal store: one member's trajectories for one split, in one .npz file.

- ``tokens``   [A] unicode, ``"<instance>_<sample>"`` in the split's order
- ``traj``     [A, P, N, T, 2] float32, GLOBAL coordinates
- ``prob``     [A, P, N] float32, non-negative, each pass sums to 1
- ``meta``     0-d unicode: JSON with model, variant, seed, passes, data_hash,
  checkpoint_sha256, split, created
- ``checksum`` 0-d unicode: sha256 over the four entries above (``_digest``)

No pickled objects; written under a temp name and renamed.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import MemberMismatchError, ProposalFileError

REQUIRED_META = (
    "model",
    "variant",
    "seed",
    "passes",
    "data_hash",
    "checkpoint_sha256",
    "split",
    "created",
)
PROB_SUM_TOLERANCE = 1e-3
_ENTRIES = ("tokens", "traj", "prob", "meta", "checksum")


@dataclass
class ProposalSet:
    """One member's proposals for one split (arrays as stored, global coordinates)."""

    tokens: list[str]
    traj: np.ndarray  # [A, P, N, T, 2] float32, global
    prob: np.ndarray  # [A, P, N] float32
    meta: dict[str, Any]
    path: Path | None = None

    @property
    def passes(self) -> int:
        return int(self.traj.shape[1])

    @property
    def modes(self) -> int:
        return int(self.traj.shape[2])


def _digest(tokens: np.ndarray, traj: np.ndarray, prob: np.ndarray, meta_json: str) -> str:
    h = hashlib.sha256()
    h.update("\n".join(tokens.tolist()).encode("utf-8"))
    h.update(b"\0traj")
    h.update(str(traj.shape).encode())
    h.update(np.ascontiguousarray(traj, dtype="<f4").tobytes())
    h.update(b"\0prob")
    h.update(str(prob.shape).encode())
    h.update(np.ascontiguousarray(prob, dtype="<f4").tobytes())
    h.update(b"\0meta")
    h.update(meta_json.encode("utf-8"))
    return h.hexdigest()


def validate_proposals(
    tokens: list[str], traj: np.ndarray, prob: np.ndarray, meta: dict, where: str
) -> None:
    """Refuse shapes, values and metadata that would poison an ensemble (one-line errors)."""
    missing = [key for key in REQUIRED_META if key not in meta]
    if missing:
        raise ProposalFileError(f"{where}: meta lacks {missing}; write it with save_proposals(...)")
    if traj.ndim != 5 or traj.shape[-1] != 2:
        raise ProposalFileError(
            f"{where}: traj has shape {tuple(traj.shape)}, expected [A, P, N, T, 2]"
        )
    if prob.shape != traj.shape[:3]:
        raise ProposalFileError(
            f"{where}: prob has shape {tuple(prob.shape)}, expected {tuple(traj.shape[:3])} "
            "(one probability per agent, pass and mode)"
        )
    if len(tokens) != traj.shape[0]:
        raise ProposalFileError(
            f"{where}: {len(tokens)} tokens but traj holds {traj.shape[0]} agents"
        )
    if int(meta["passes"]) != traj.shape[1]:
        raise ProposalFileError(
            f"{where}: meta.passes = {meta['passes']} but traj holds {traj.shape[1]} passes"
        )
    bad_traj = ~np.isfinite(traj).reshape(traj.shape[0], -1).all(axis=1)
    if bad_traj.any():
        first = int(np.argmax(bad_traj))
        raise ProposalFileError(
            f"{where}: NaN/inf trajectory for {int(bad_traj.sum())} agents, first token "
            f"{tokens[first]!r}; re-run the member's inference"
        )
    bad_prob = ~np.isfinite(prob).reshape(prob.shape[0], -1).all(axis=1)
    if bad_prob.any():
        first = int(np.argmax(bad_prob))
        raise ProposalFileError(f"{where}: NaN/inf probability, first token {tokens[first]!r}")
    negative = (prob < 0).reshape(prob.shape[0], -1).any(axis=1)
    if negative.any():
        first = int(np.argmax(negative))
        raise ProposalFileError(
            f"{where}: negative probability, first token {tokens[first]!r}; "
            "probabilities must be >= 0"
        )
    off = (np.abs(prob.sum(axis=2) - 1.0) > PROB_SUM_TOLERANCE).any(axis=1)
    if off.any():
        first = int(np.argmax(off))
        raise ProposalFileError(
            f"{where}: probabilities of a pass do not sum to 1 (tolerance "
            f"{PROB_SUM_TOLERANCE}), first token {tokens[first]!r}; normalise per pass"
        )


def save_proposals(
    path: str | os.PathLike,
    tokens: list[str],
    traj: np.ndarray,
    prob: np.ndarray,
    meta: dict[str, Any],
) -> Path:
    """Validate and write one member's proposals atomically; returns the final path."""
    path = Path(path)
    tokens = [str(t) for t in tokens]
    traj = np.asarray(traj, dtype=np.float32)
    prob = np.asarray(prob, dtype=np.float32)
    validate_proposals(tokens, traj, prob, meta, where=str(path))
    meta_json = json.dumps(meta, sort_keys=True, default=str)
    token_array = np.array(tokens, dtype=np.str_)
    checksum = _digest(token_array, traj, prob, meta_json)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            np.savez(
                handle,
                tokens=token_array,
                traj=traj,
                prob=prob,
                meta=np.array(meta_json, dtype=np.str_),
                checksum=np.array(checksum, dtype=np.str_),
            )
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


def _read_entries(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as archive:
            missing = [name for name in _ENTRIES if name not in archive.files]
            if missing:
                raise ProposalFileError(
                    f"{path}: not a proposal file (lacks {missing}); rewrite it with save_proposals"
                )
            return {name: archive[name] for name in _ENTRIES}
    except ProposalFileError:
        raise
    except FileNotFoundError as exc:
        raise ProposalFileError(f"{path}: proposal file not found") from exc
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise ProposalFileError(
            f"{path}: corrupted or truncated proposal file ({type(exc).__name__}); "
            "delete it and re-run the member's inference"
        ) from exc


def load_proposals(
    path: str | os.PathLike, expected_tokens: list[str] | np.ndarray | None = None
) -> ProposalSet:
    """Read, checksum-verify and validate a proposal file; optionally match a split's tokens."""
    path = Path(path)
    entries = _read_entries(path)
    meta_json = str(entries["meta"])
    checksum = _digest(entries["tokens"], entries["traj"], entries["prob"], meta_json)
    if checksum != str(entries["checksum"]):
        raise ProposalFileError(
            f"{path}: checksum mismatch (corrupted file); delete it and re-run the member's "
            "inference"
        )
    try:
        meta = json.loads(meta_json)
    except json.JSONDecodeError as exc:
        raise ProposalFileError(f"{path}: meta is not valid JSON") from exc
    tokens = entries["tokens"].tolist()
    traj = entries["traj"].astype(np.float32, copy=False)
    prob = entries["prob"].astype(np.float32, copy=False)
    validate_proposals(tokens, traj, prob, meta, where=str(path))
    if expected_tokens is not None:
        check_tokens(tokens, list(expected_tokens), str(path), "the split's targets")
    return ProposalSet(tokens=tokens, traj=traj, prob=prob, meta=meta, path=path)


def check_tokens(tokens: list[str], expected: list[str], where: str, against: str) -> None:
    """Refuse tokens that differ from ``expected`` in set or order (one line, with an example)."""
    if tokens == expected:
        return
    have, want = set(tokens), set(expected)
    if have != want:
        extra = sorted(have - want)
        missing = sorted(want - have)
        example = f"e.g. missing {missing[0]!r}" if missing else f"e.g. extra {extra[0]!r}"
        raise MemberMismatchError(
            f"{where}: tokens differ from {against} ({len(missing)} missing, {len(extra)} "
            f"extra, {example}); re-run inference on the same data cache"
        )
    if len(tokens) != len(expected):
        raise MemberMismatchError(f"{where}: duplicate tokens compared with {against}")
    first = next(i for i, (a, b) in enumerate(zip(tokens, expected)) if a != b)
    raise MemberMismatchError(
        f"{where}: same tokens as {against} but in a different order (first at index {first}: "
        f"{tokens[first]!r} vs {expected[first]!r}); write proposals in the split's order"
    )
