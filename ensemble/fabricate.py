"""Fabricated members and targets for tests and benchmarks (no training needed).

Each target moves along one of three manoeuvres (straight, left, right arcs) with
known probabilities; the ground truth and the oracle futures are drawn from that
distribution. Every member proposes noisy versions of the manoeuvres with
probabilities that over-trust "straight", each family with its own bias, so
different members agree on their most probable mode: exactly the situation
where Top-k collapses and MBRM's coverage pays (the paper's Sec. on proposals).
Files are written in the real layout (``<root>/cache/<hash>/<split>/targets.npz``
+ manifest, ``<root>/members/<model>/<variant>/seed=<s>/proposals/<split>.npz``).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ensemble.proposals import save_proposals

STEP_SECONDS = 0.5
CURVATURES = np.array([0.0, 0.035, -0.035])  # 1/m: straight, left, right
TRUE_MANOEUVRE_PROB = np.array([0.5, 0.25, 0.25])
FAMILY_BIAS = {"lapred": 1.5, "laformer": 0.9, "pgp": 1.1, "cv": 3.0}


@dataclass
class FakeTargets:
    tokens: list[str]
    gt: np.ndarray  # [A, T, 2] global
    pose: np.ndarray  # [A, 3]
    map_name: list[str]
    oracle: np.ndarray  # [A, F, T, 2] global
    speed: np.ndarray  # [A]


def arc(curvature: float | np.ndarray, speed: np.ndarray, steps: int) -> np.ndarray:
    """Agent-frame paths (heading +y) ``[..., T, 2]`` along arcs of the given curvature."""
    s = speed[..., None] * STEP_SECONDS * np.arange(1, steps + 1)
    c = np.asarray(curvature, dtype=float)[..., None]
    small = np.abs(c) < 1e-9
    safe = np.where(small, 1.0, c)
    x = np.where(small, 0.0, (1 - np.cos(safe * s)) / safe)
    y = np.where(small, s, np.sin(safe * s) / safe)
    return np.stack([x, y], axis=-1)


def to_global(local: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Agent frame (+y ahead) -> global for ``local [A, ..., T, 2]`` and ``pose [A, 3]``."""
    angle = pose[:, 2] - np.pi / 2
    cos, sin = np.cos(angle), np.sin(angle)
    shape = (-1,) + (1,) * (local.ndim - 2)
    x = local[..., 0] * cos.reshape(shape) - local[..., 1] * sin.reshape(shape)
    y = local[..., 0] * sin.reshape(shape) + local[..., 1] * cos.reshape(shape)
    return np.stack([x + pose[:, 0].reshape(shape), y + pose[:, 1].reshape(shape)], axis=-1)


def _draw_futures(rng, speed, count, steps):
    agents = speed.shape[0]
    which = rng.choice(3, size=(agents, count), p=TRUE_MANOEUVRE_PROB)
    curvature = CURVATURES[which] + rng.normal(0, 0.003, size=which.shape)
    speeds = speed[:, None] * rng.uniform(0.9, 1.1, size=which.shape)
    return arc(curvature, speeds, steps)


def fabricate_targets(
    agents: int, seed: int = 0, steps: int = 12, oracle_futures: int = 32, prefix: str = "t"
) -> FakeTargets:
    rng = np.random.default_rng(seed)
    pose = np.stack(
        [
            rng.uniform(200, 1800, agents),
            rng.uniform(200, 1800, agents),
            rng.uniform(-np.pi, np.pi, agents),
        ],
        axis=1,
    )
    speed = rng.uniform(3.0, 9.0, agents)
    gt_local = _draw_futures(rng, speed, 1, steps)[:, 0]
    oracle_local = _draw_futures(rng, speed, oracle_futures, steps)
    tokens = [f"{prefix}inst{i:05d}_{prefix}samp{i:05d}" for i in range(agents)]
    return FakeTargets(
        tokens=tokens,
        gt=to_global(gt_local, pose).astype(np.float32),
        pose=pose,
        map_name=["singapore-onenorth"] * agents,
        oracle=to_global(oracle_local, pose).astype(np.float32),
        speed=speed,
    )


def write_targets(
    root: Path,
    data_hash: str,
    split: str,
    targets: FakeTargets,
    dataroot: str | None = None,
    with_oracle: bool = True,
) -> Path:
    folder = Path(root) / "cache" / data_hash / split
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {
        "tokens": np.array(targets.tokens, dtype=np.str_),
        "gt": targets.gt,
        "pose": targets.pose,
        "map_name": np.array(targets.map_name, dtype=np.str_),
    }
    if with_oracle and targets.oracle is not None:
        arrays["oracle"] = targets.oracle
    np.savez(folder / "targets.npz", **arrays)
    digest = hashlib.sha256((folder / "targets.npz").read_bytes()).hexdigest()
    manifest = {
        "split": split,
        "dataroot": dataroot,
        "key": data_hash,
        "targets": {"file": "targets.npz", "sha256": digest},
    }
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def member_proposals(
    targets: FakeTargets, model: str, seed: int, passes: int = 1, modes: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """``traj [A, P, N, T, 2]`` global and ``prob [A, P, N]`` of one fabricated member."""
    family_seed = sum(ord(c) for c in model)
    rng = np.random.default_rng(1000 * seed + family_seed)
    agents, steps = targets.gt.shape[0], targets.gt.shape[1]
    bias = FAMILY_BIAS.get(model, 1.0)
    # Modes: mostly near straight (over-confident), some on the turns.
    manoeuvre = rng.choice(3, size=(agents, modes), p=[0.6, 0.2, 0.2])
    curvature = CURVATURES[manoeuvre] + rng.normal(0, 0.004, size=manoeuvre.shape)
    speed = targets.speed[:, None] * rng.uniform(0.85, 1.15, size=manoeuvre.shape)
    logits = rng.normal(0, 0.5, size=manoeuvre.shape) + bias * (manoeuvre == 0)
    trajs, probs = [], []
    for _ in range(passes):
        jitter = 0.0 if passes == 1 else rng.normal(0, 0.002, size=manoeuvre.shape)
        local = arc(curvature + jitter, speed, steps)
        local += rng.normal(0, 0.15, size=local.shape).cumsum(axis=-2) * 0.3
        noisy = logits + (0.0 if passes == 1 else rng.normal(0, 0.2, size=logits.shape))
        prob = np.exp(noisy - noisy.max(axis=1, keepdims=True))
        trajs.append(to_global(local, targets.pose))
        probs.append(prob / prob.sum(axis=1, keepdims=True))
    return (
        np.stack(trajs, axis=1).astype(np.float32),
        np.stack(probs, axis=1).astype(np.float32),
    )


def write_member(
    root: Path,
    targets: FakeTargets,
    model: str,
    variant: str,
    seed: int,
    split: str,
    data_hash: str,
    passes: int = 1,
    modes: int = 10,
) -> Path:
    directory = Path(root) / "members" / model / variant / f"seed={seed}"
    traj, prob = member_proposals(targets, model, seed, passes, modes)
    meta = {
        "model": model,
        "variant": variant,
        "seed": seed,
        "passes": passes,
        "data_hash": data_hash,
        "checkpoint_sha256": "0" * 64,
        "split": split,
        "created": "fabricated",
    }
    (directory / "checkpoints").mkdir(parents=True, exist_ok=True)
    (directory / "member.yaml").write_text(f"model: {model}\nvariant: {variant}\nseed: {seed}\n")
    return save_proposals(
        directory / "proposals" / f"{split}.npz", targets.tokens, traj, prob, meta
    )


def fabricate_world(
    root: str | Path,
    agents: int = 40,
    families: tuple[str, ...] = ("lapred", "laformer", "pgp"),
    seeds: int = 4,
    dropout_passes: int = 0,
    splits: tuple[str, ...] = ("val", "train_val"),
    data_hash: str = "fakehash",
    dataroot: str | None = None,
    targets_by_split: dict[str, FakeTargets] | None = None,
) -> dict[str, FakeTargets]:
    """Targets for each split and ``seeds`` members per family (+ one dropout member each)."""
    root = Path(root)
    made = {}
    for index, split in enumerate(splits):
        targets = (targets_by_split or {}).get(split) or fabricate_targets(
            agents, seed=100 + index, prefix=split.replace("_", "")
        )
        write_targets(root, data_hash, split, targets, dataroot)
        for family in families:
            for seed in range(seeds):
                write_member(root, targets, family, "deterministic", seed, split, data_hash)
            if dropout_passes:
                write_member(
                    root, targets, family, "dropout", 0, split, data_hash, passes=dropout_passes
                )
        made[split] = targets
    return made
