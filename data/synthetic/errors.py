"""The generator's error type: one clear line naming what is wrong and how to fix it."""

from common.errors import UsageError


class WorldError(UsageError, ValueError):
    """Bad input to the synthetic world generator (preset, seed, output folder)."""
