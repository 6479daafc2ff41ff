"""The one wrapper of every Hydra program (train.py, evaluate.py, python -m data.preprocess).

    main = program("train.py", config_name="train")(train_member)
    if __name__ == "__main__":
        main()

The project's errors (``MbrmError``), Hydra's composition errors (unknown config names,
malformed overrides, values of the wrong type, unknown keys) and folders that cannot be
created end as one line on stderr, ``<program>: error: <message>``, and exit status 2.
Anything else is a bug and keeps its traceback. ``MBRM_FULL_ERROR=1`` shows every traceback.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import hydra
from hydra.errors import (
    CompactHydraException,
    HydraException,
    MissingConfigException,
    OverrideParseException,
)
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from common.config_groups import CONFIG_DIR
from common.errors import MbrmError
from common.settings import describe

EXIT_USAGE = 2


def full_error() -> bool:
    """Developers' switch: MBRM_FULL_ERROR=1 lets every error raise with its traceback."""
    return bool(os.environ.get("MBRM_FULL_ERROR"))


def flatten(text: str) -> str:
    return " ".join(text.split())


def error_line(error: BaseException) -> str | None:
    """The one line for an error the user can fix, or None for a bug."""
    if isinstance(error, MbrmError):
        return flatten(str(error)) or type(error).__name__
    if isinstance(error, MissingConfigException) and error.missing_cfg_file is not None:
        return unknown_config_line(error.missing_cfg_file, error.options)
    if isinstance(error, OverrideParseException):
        return (
            f"malformed override {error.override!r}: write key=value, e.g. seed=0 or k=[1,5] "
            "(quote values with spaces or commas)"
        )
    if isinstance(error, OmegaConfBaseException):
        return describe(error)
    if isinstance(error, HydraException) and isinstance(error.__cause__, OmegaConfBaseException):
        return describe(error.__cause__)
    if isinstance(error, CompactHydraException):  # Hydra's own short report of a bad command
        return f"bad command line: {flatten(str(error))}"
    if isinstance(error, OSError) and error.filename is not None:
        return folder_line(error)
    return None


def unknown_config_line(missing: str, options) -> str:
    group, _, name = missing.rpartition("/")
    if not group:
        return f"unknown config {name!r}: no {CONFIG_DIR / name}.yaml"
    where = f"no {CONFIG_DIR / group / name}.yaml" if name else "an empty name"
    return f"unknown {group} {name!r} ({where}); valid: {', '.join(options or [])}"


def folder_line(error: OSError) -> str:
    """A file or folder the program could not write or read, and what to do about it."""
    path = Path(error.filename)
    blocker = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        return (
            f"cannot create {path}: {blocker} is a file, not a folder; choose another folder "
            "(set paths.root, or the setting naming the folder) or move the file"
        )
    return (
        f"cannot write or read {path}: {error.strerror}; choose another folder "
        "(paths.root=...) or fix its permissions"
    )


@contextlib.contextmanager
def one_line_errors(program: str) -> Iterator[None]:
    """Errors the user can fix -> ``<program>: error: <line>`` on stderr and exit 2."""
    if full_error():
        yield
        return
    try:
        yield
    except Exception as error:
        line = error_line(error)
        if line is None:
            raise
        print(f"{program}: error: {line}", file=sys.stderr, flush=True)
        sys.exit(EXIT_USAGE)


def program(
    name: str, config_name: str
) -> Callable[[Callable[[DictConfig], Any]], Callable[[], None]]:
    """Decorator: ``task(cfg)`` -> the program's ``main()`` (Hydra's, inside one-line errors)."""

    def decorate(task: Callable[[DictConfig], Any]) -> Callable[[], None]:
        @functools.wraps(task)  # Hydra names the job (and its log) after ``task``'s file
        def job(cfg: DictConfig) -> Any:
            with one_line_errors(name):
                return task(cfg)

        run_hydra = hydra.main(
            config_path=str(CONFIG_DIR), config_name=config_name, version_base="1.3"
        )(job)

        def main() -> None:
            # Hydra then raises its composition errors (unknown config names, bad values, an
            # uncreatable run folder) instead of printing a multi-line report of its own.
            os.environ["HYDRA_FULL_ERROR"] = "1"
            with one_line_errors(name):
                run_hydra()

        return main

    return decorate
