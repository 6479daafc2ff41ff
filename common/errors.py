"""Every error the project raises on purpose, in one place.

An ``MbrmError`` message is one line naming the file or setting at fault and the fix; the
program wrapper (``common.entry``) prints it and exits 2. Each package raises its own
subclass below, so a caller can catch one part's errors (``DataError``) or all of them.
"""

from __future__ import annotations


class MbrmError(Exception):
    """Bad input or a bad request, explained in one line (file or setting, and the fix)."""


# -- what the user asked for -----------------------------------------------------------
class UsageError(MbrmError):
    """A problem with what the user asked a program for (its command line or config)."""


class SettingError(UsageError):
    """A config setting of the wrong type, out of its range, missing or unknown."""


# -- data/ ------------------------------------------------------------------------------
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


class WorldError(UsageError, ValueError):
    """Bad input to the synthetic world generator (preset, seed, output folder)."""


# -- models/ ----------------------------------------------------------------------------
class ModelError(MbrmError):
    """A member model cannot be built or cannot continue training."""


class NonFiniteLossError(ModelError):
    """A loss became NaN or infinite; the message names the global step and the samples."""


# -- ensemble/ --------------------------------------------------------------------------
class EnsembleError(MbrmError):
    """Bad input to ensemble composition; the message names the fix."""


class ProposalFileError(EnsembleError):
    """A proposal file is corrupted, truncated or holds invalid values."""


class MissingMemberError(EnsembleError):
    """An ensemble names a member (or proposal file) that is not on disk."""


class MemberMismatchError(EnsembleError):
    """Members disagree on tokens or data cache hash, or disagree with the targets."""


class PredictionFileError(EnsembleError):
    """A prediction file (the nuScenes challenge format) is unreadable, malformed or does not
    fit the split it is pooled on."""


# -- metrics/ ---------------------------------------------------------------------------
class MetricsError(MbrmError, ValueError):
    """Bad input to a metric, the devkit evaluation or a submission file."""


# -- experiments/ -----------------------------------------------------------------------
class ExperimentError(MbrmError):
    """Bad input to an evaluation (its settings, result folder or figure options)."""


class ResultsExistError(ExperimentError):
    """A result folder exists and force=true was not given."""
