"""The error type the metrics raise for bad input (one line, names the field and the fix)."""


class MetricsError(ValueError):
    """Bad input to a metric, the devkit evaluation or a submission file."""
