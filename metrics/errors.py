"""The error type the metrics raise for bad input (one line, names the field and the fix)."""

from common.errors import MbrmError


class MetricsError(MbrmError, ValueError):
    """Bad input to a metric, the devkit evaluation or a submission file."""
