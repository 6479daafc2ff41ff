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
        lines = str(error).strip().splitlines()
        key = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("full_key:")), "")
        cause = error.__cause__
        detail = f"{type(cause).__name__}: {cause}" if cause is not None else " ".join(lines[1:2])
        where = lines[0].rstrip(":") if lines else "a _target_"
        section = f"the {key}.* overrides" if key else "the overrides"
        return f"bad configuration: {where}: {' '.join(detail.split())}; check {section}"
    return None


def _die(program: str, message: str) -> None:
    print(f"{program}: error: {message}", file=sys.stderr, flush=True)
    sys.exit(EXIT_USAGE)


# -- arguments, checked before Hydra composes the config -----------------------------------
def precheck_arguments(arguments: list[str], config_dir: str | Path) -> str | None:
    """One line for what Hydra would answer with a multi-line report (or a stack trace):
    malformed overrides, unknown config names of a group, and a ``paths.root`` that cannot be
    a folder. None when the arguments look fine; Hydra and the program check the rest."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    config_dir = Path(config_dir)
    overrides = [a for a in arguments if not a.startswith("-")]
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except HydraException as exc:
        first = str(exc).strip().splitlines()[0]
        return f"malformed override ({first}); write key=value, e.g. seed=0 or k=[1,5]"
    for override in parsed:
        key = override.key_or_group
        if override.is_delete() or key.startswith("hydra"):
            continue
        group = config_dir / key
        if group.is_dir() and override.value_type is not None:
            values = (
                list(override.sweep_string_iterator())
                if override.is_sweep_override()
                else [override.value()]
            )
            valid = sorted(p.stem for p in group.glob("*.yaml"))
            for value in values:
                if isinstance(value, str) and value not in valid:
                    missing = f"no {group / value}.yaml" if value else "an empty name"
                    return f"unknown {key} {value!r} ({missing}); valid: {', '.join(valid)}"
        if key == "paths.root" and not override.is_sweep_override():
            problem = _not_a_folder(Path(str(override.value())))
            if problem is not None:
                return problem
    return None


def _not_a_folder(root: Path) -> str | None:
    """Why ``root`` cannot be (created as) a folder, or None."""
    for path in (root, *root.parents):
        if path.exists():
            if not path.is_dir():
                return (
                    f"paths.root={root} cannot be a folder: {path} is a file; "
                    "set paths.root to a writable folder"
                )
            return None
    return None


def exit_on_bad_arguments(program: str, config_dir: str | Path) -> None:
    """Call before a Hydra main: print the one-line problem with ``sys.argv`` and exit 2."""
    if os.environ.get("MBRM_FULL_ERROR"):
        return
    problem = precheck_arguments(sys.argv[1:], config_dir)
    if problem is not None:
        _die(program, problem)
