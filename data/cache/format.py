"""The cache's files: the key, the shard layout, and checksummed writes and reads.

Every file is written under a temp name and renamed; ``read_verified_npz`` reads a file
once, hashes those bytes and parses them, so a file is never half-read nor hashed twice.
Only numpy arrays are stored, loaded with ``allow_pickle=False``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path

import numpy as np

from data import devkit
from data.config import SampleSettings

FORMAT_VERSION = 1
FIXED_FIELDS = ("pose", "gt_global", "hist", "hist_mask", "gt", "cand_label")
VARIABLE_FIELDS = (
    "agents",
    "agents_mask",
    "agents_type",
    "lane_ids",
    "lane_is_start",
    "lane_visit",
    "cand",
    "cand_agent",
)
EDGE_FIELDS = ("succ", "prox", "agent_lane")  # [2, E] per sample, stored as [E, 2]


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cache_key(dataroot: Path, version: str, settings: SampleSettings, shard_size: int) -> str:
    """Hash of everything that changes a cached sample: settings, shard size, the dataroot's
    content and ``FORMAT_VERSION``."""
    payload = {
        "format_version": FORMAT_VERSION,
        "version": version,
        "settings": settings.as_dict(),
        "shard_size": shard_size,
        "dataroot": devkit.dataroot_fingerprint(dataroot, version),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Write ``arrays`` atomically; returns the file's sha256."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    digest = sha256_file(tmp)
    tmp.replace(path)
    return digest


def write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)


def read_verified_npz(path: Path, sha256: str) -> dict[str, np.ndarray] | None:
    """The arrays of ``path`` if its bytes match ``sha256``, else None (missing or changed)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    if hashlib.sha256(data).hexdigest() != sha256:
        return None
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def pack_records(records: list[dict]) -> dict[str, np.ndarray]:
    """Records -> one shard's arrays: variable-length fields as a flat array + ``<field>__ptr``."""
    out: dict[str, np.ndarray] = {
        "token": np.asarray([r["token"] for r in records], dtype=str),
        "map_name": np.asarray([r["map_name"] for r in records], dtype=str),
    }
    for f in FIXED_FIELDS:
        out[f] = np.stack([np.asarray(r[f]) for r in records]) if records else np.zeros(0)
    for f in VARIABLE_FIELDS + EDGE_FIELDS:
        parts = [np.asarray(r[f]).T if f in EDGE_FIELDS else np.asarray(r[f]) for r in records]
        sizes = [len(p) for p in parts]
        out[f] = np.concatenate(parts) if parts else np.zeros(0)
        out[f + "__ptr"] = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    return out


def unpack_record(shard: dict[str, np.ndarray], i: int) -> dict:
    rec = {"token": str(shard["token"][i]), "map_name": str(shard["map_name"][i])}
    for f in FIXED_FIELDS:
        rec[f] = shard[f][i]
    for f in VARIABLE_FIELDS + EDGE_FIELDS:
        ptr = shard[f + "__ptr"]
        part = shard[f][ptr[i] : ptr[i + 1]]
        rec[f] = part.T if f in EDGE_FIELDS else part
    return rec
