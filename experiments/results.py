"""Atomic result folders: write everything under a temp name, then rename.

A killed evaluation leaves only a ``.<name>.tmp-*`` folder (cleaned by the next
run), never a half-written ``<name>/``; an existing ``<name>/`` is replaced only
with ``force=true``, and only after the new folder is complete.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from experiments.errors import ExperimentError, ResultsExistError
from experiments.tables import to_csv, to_markdown


class ResultFolder:
    """``<results_dir>/<name>/`` of one evaluate run."""

    def __init__(self, results_dir: str | Path, name: str, force: bool = False) -> None:
        self.results_dir = Path(results_dir)
        self.name = name
        self.force = force
        self.final = self.results_dir / name

    def check(self) -> None:
        """Fail before any work: an existing result without force, or an unwritable folder."""
        if self.final.exists() and not self.force:
            raise ResultsExistError(
                f"results {self.final} already exist: pass force=true to replace them "
                "(or name=<other> to keep both)"
            )
        try:
            self.results_dir.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=self.results_dir, prefix=".probe-"):
                pass
        except OSError as exc:
            raise ExperimentError(
                f"cannot write results into {self.results_dir} ({exc.strerror}); make it "
                "writable or set paths.root=<writable folder>"
            ) from exc

    def write(
        self,
        results: dict,
        figures: Callable[[Path], None] | None = None,
        extra: Callable[[Path], None] | None = None,
    ) -> Path:
        """Write table.md, table.csv, results.json, figures/ (and extras) atomically."""
        self.check()

        def fill(tmp: Path) -> None:
            (tmp / "figures").mkdir()
            (tmp / "table.md").write_text(to_markdown(results["rows"]))
            (tmp / "table.csv").write_text(to_csv(results["rows"]))
            (tmp / "results.json").write_text(json.dumps(results, indent=2, default=_jsonable))
            if figures is not None:
                figures(tmp / "figures")
            if extra is not None:
                extra(tmp)

        return write_folder(self.results_dir, self.name, fill)


def write_folder(parent: Path, name: str, fill: Callable[[Path], None]) -> Path:
    """``parent/name`` filled by ``fill(tmp)`` in a temp folder, then swapped in: a failed or
    killed write leaves the old folder (if any) as it was."""
    parent.mkdir(parents=True, exist_ok=True)
    for stale in parent.glob(f".{name}.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=parent))
    tmp.chmod(0o777 & ~_umask())  # mkdtemp makes 0700; results are meant to be shared
    final, old = parent / name, parent / f".{name}.old-{os.getpid()}"
    try:
        fill(tmp)
        if final.exists():
            os.replace(final, old)
        os.replace(tmp, final)
    except BaseException:
        if old.exists() and not final.exists():
            os.replace(old, final)  # the swap failed half-way: put the old folder back
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
    return final


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)
