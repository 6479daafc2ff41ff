"""Project error types for the member models (one-line messages that name the fix)."""

from __future__ import annotations

from common.errors import MbrmError


class ModelError(MbrmError):
    """A member model cannot be built or cannot continue training."""


class NonFiniteLossError(ModelError):
    """A loss became NaN or infinite; the message names the global step and the samples."""
