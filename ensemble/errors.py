"""The one error type of the ensemble/evaluation layer.

CLIs catch it and print its one-line message (file, field, fix) instead of a
stack trace; subclasses only sort the causes for tests and callers.
"""


class EnsembleError(Exception):
    """Bad input to ensemble composition or evaluation; the message names the fix."""


class ProposalFileError(EnsembleError):
    """A proposal file is corrupted, truncated or holds invalid values."""


class MissingMemberError(EnsembleError):
    """An ensemble names a member (or proposal file) that is not on disk."""


class MemberMismatchError(EnsembleError):
    """Members disagree on tokens or data cache hash, or disagree with the targets."""


class ResultsExistError(EnsembleError):
    """A result folder exists and force=true was not given."""
