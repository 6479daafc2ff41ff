"""One-line errors for the command-line entry points.

Every part of the project raises its own error type with a message that
names the file, the field and the fix. The CLIs print that message on one
line and exit non-zero instead of showing a stack trace.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

PROJECT_PACKAGES = {
    "data",
    "models",
    "ensemble",
    "sampling",
    "metrics",
    "cli",
    "train",
    "evaluate",
    "__main__",
}
EXIT_USAGE = 2


class UsageError(ValueError):
    """A problem with what the user asked for, explained in one line."""


def _is_project_error(error: BaseException) -> bool:
    module = type(error).__module__.split(".")[0]
    return module in PROJECT_PACKAGES


@contextlib.contextmanager
def one_line_errors(program: str) -> Iterator[None]:
    """Turn the project's errors (and config / file-system ones) into one line + exit 2."""
    if os.environ.get("MBRM_FULL_ERROR"):  # developers: see the whole trace
        yield
        return
    try:
        yield
    except MissingMandatoryValue as error:
        key = getattr(error, "full_key", None) or "a value"
        _die(
            program, f"missing required setting '{key}': pass it on the command line, e.g. {key}=0"
        )
    except OmegaConfBaseException as error:
        _die(program, f"bad configuration: {str(error).splitlines()[0]}")
    except (PermissionError, IsADirectoryError, NotADirectoryError) as error:
        _die(
            program,
            f"cannot write or read '{error.filename}': {error.strerror}; choose another folder (paths.root=...) or fix its permissions",
        )
    except Exception as error:
        message = _config_error_line(error)
        if message is None:
            if not _is_project_error(error):
                raise
            text = str(error).strip()
            message = text.splitlines()[0] if text else type(error).__name__
        _die(program, message)


def _config_error_line(error: BaseException) -> str | None:
    """One line for the config errors raised by the libraries we hand settings to."""
    name = type(error).__name__
    text = " ".join(str(error).split())
    if name == "MisconfigurationException":  # Lightning rejecting a trainer / model setting
        return f"bad trainer setting: {text} (fix the model.* / trainer.* override)"
    if name == "InstantiationException":  # Hydra could not build a _target_ from the config
        cause = error.__cause__
        detail = f"{type(cause).__name__}: {cause}" if cause is not None else text
        return f"bad configuration: {' '.join(detail.split())} (check the overrides of that section)"
    return None


def _die(program: str, message: str) -> None:
    print(f"{program}: error: {message}", file=sys.stderr, flush=True)
    sys.exit(EXIT_USAGE)
