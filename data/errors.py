"""The data pipeline's errors: one line naming the path or field at fault and the fix."""

from __future__ import annotations

from common.errors import MbrmError


class DataError(MbrmError):
    """Bad input: a dataroot, table, map, split or cache the pipeline cannot use."""


class SampleError(DataError):
    """One prediction sample that cannot be built (the run stops unless skip_errors)."""

    def __init__(self, token: str, reason: str):
        super().__init__(
            f"sample {token}: {reason} (set data.skip_errors=true to skip such samples; "
            "they are listed in the cache manifest)"
        )
        self.token = token
        self.reason = reason
