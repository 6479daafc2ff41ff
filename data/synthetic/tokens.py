"""Deterministic 32-hex tokens (no underscores, as the prediction split requires)."""

from __future__ import annotations

import hashlib


class TokenMaker:
    def __init__(self, seed: int, namespace: str) -> None:
        self._prefix = f"mbrm|{namespace}|{seed}|"

    def __call__(self, kind: str, *ids: object) -> str:
        key = self._prefix + kind + "|" + "|".join(map(str, ids))
        return hashlib.md5(key.encode()).hexdigest()
