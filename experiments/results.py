"""Result folders: table.md, table.csv and results.json, written atomically.

Everything is written under a temp name, then renamed: a killed evaluation leaves only a
``.<name>.tmp-*`` folder (cleaned by the next run), never a half-written ``<name>/``; an
existing ``<name>/`` is replaced only with ``force=true``, and only after the new folder is
complete. table.md is the paper-shaped table of every row (every metric, every k),
table.csv the long format; results.json holds the rows, findings and markdown.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.errors import ExperimentError, ResultsExistError
from common.markdown import mean_std, table
from experiments.scoring import METRIC_KEYS

ROW_KEYS = (
    "method",
    "ensemble",
    "k",
    "minADE",
    "minFDE",
    "MR",
    "offroad",
    "true_minADE",
    "true_minFDE",
)
WIDE_METRICS = METRIC_KEYS  # table.md's columns: every metric a Scorer row holds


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


def to_markdown(rows: list[dict]) -> str:
    """One line per (ensemble, method[, proposals]), one column per metric and k (paper layout).

    A metric column appears only when some row has a value for it; per-seed spreads
    (``*_std``) print as ``mean ± std``.
    """
    ks = sorted({int(r["k"]) for r in rows})
    with_proposals = any("proposals" in r for r in rows)
    groups: dict[tuple, dict[int, dict]] = {}
    for r in rows:
        key = (r["ensemble"], r["method"], r.get("proposals"))
        groups.setdefault(key, {})[int(r["k"])] = r
    metrics = [m for m in WIDE_METRICS if any(r.get(m) is not None for r in rows)]
    header = ["Model(s)", "Method"] + (["proposals"] if with_proposals else [])
    header += [f"{m}_{k}" for m in metrics for k in ks]
    lines = []
    for (ensemble, method, proposals), by_k in groups.items():
        cells = [str(ensemble), str(method)] + ([_fmt(proposals)] if with_proposals else [])
        lines.append(cells + [mean_std(by_k.get(k), m) for m in metrics for k in ks])
    return table(header, lines) + "\n"


def _fmt(value) -> str:
    return "–" if value is None else str(value)


def to_csv(rows: list[dict]) -> str:
    """Long format: one CSV line per results row; the documented keys first, extras after."""
    extras = sorted({key for r in rows for key in r} - set(ROW_KEYS))
    fields = list(ROW_KEYS) + extras
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow(
            {key: ("" if r.get(key) is None else _csv_value(r.get(key))) for key in fields}
        )
    return buffer.getvalue()


def _csv_value(value):
    if isinstance(value, list | tuple):
        return " ".join(str(v) for v in value)
    return value
