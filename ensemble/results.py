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

from ensemble.errors import EnsembleError, ResultsExistError
from ensemble.tables import to_csv, to_markdown


class ResultFolder:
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
            raise EnsembleError(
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
        for stale in self.results_dir.glob(f".{self.name}.tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{self.name}.tmp-", dir=self.results_dir))
        tmp.chmod(0o777 & ~_umask())  # mkdtemp makes 0700; results are meant to be shared
        try:
            (tmp / "figures").mkdir()
            (tmp / "table.md").write_text(to_markdown(results["rows"]))
            (tmp / "table.csv").write_text(to_csv(results["rows"]))
            (tmp / "results.json").write_text(json.dumps(results, indent=2, default=_jsonable))
            if figures is not None:
                figures(tmp / "figures")
            if extra is not None:
                extra(tmp)
            self._swap_in(tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return self.final

    def _swap_in(self, tmp: Path) -> None:
        old = None
        if self.final.exists():
            old = self.results_dir / f".{self.name}.old-{os.getpid()}"
            os.replace(self.final, old)
        os.replace(tmp, self.final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


def _jsonable(value):
    try:
        import numpy as np

        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(value)
