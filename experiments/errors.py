"""The experiments' errors: one line naming the setting or folder at fault and the fix."""

from common.errors import MbrmError


class ExperimentError(MbrmError):
    """Bad input to an evaluation (its settings, result folder or figure options)."""


class ResultsExistError(ExperimentError):
    """A result folder exists and force=true was not given."""
