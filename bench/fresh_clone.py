"""`make demo` as a new user meets it: a fresh clone, the install, the demo, timed.

    python bench/fresh_clone.py --out artifacts/fresh-clone.json [--repo .] [--workdir DIR]

Clones ``--repo`` (its committed HEAD) into a new folder, runs ``make setup`` (the venv and
the pip install of requirements.txt) and then ``make demo``, each timed by the wall clock,
and writes the times, the commit and the machine to ``--out`` (atomically), with the
markdown that README's ``fresh_clone`` block shows. A failing step stops it with that
step's exit status; nothing is written then.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.markdown import table  # noqa: E402


def timed(command: list[str], cwd: Path) -> float:
    start = time.perf_counter()
    code = subprocess.call(command, cwd=cwd)
    if code != 0:
        print(f"fresh_clone: {' '.join(command)} failed (exit {code}) in {cwd}")
        sys.exit(code)
    return time.perf_counter() - start


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def markdown(record: dict) -> str:
    def shown(seconds: float) -> str:
        return f"{seconds:.0f} s ({seconds / 60:.1f} min)"

    rows = [
        ["clone + `make setup` (venv, pip install)", shown(record["setup_s"])],
        ["`make demo` after it", shown(record["demo_s"])],
        ["in all", shown(record["total_s"])],
    ]
    head = (
        f"A fresh clone of {record['commit'][:7]} on {record['machine']}, "
        f"{record['date']} (load average {record['load_before']:.1f} when it started):"
    )
    return f"{head}\n\n{table(['step', 'wall time'], rows)}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--repo", type=Path, default=REPO)
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="mbrm-fresh-"))
    clone = workdir / "mbrm"
    load = os.getloadavg()[0]
    start = time.perf_counter()
    timed(["git", "clone", "-q", str(args.repo.resolve()), str(clone)], workdir)
    commit = subprocess.check_output(["git", "rev-parse", "HEAD"], cwd=clone, text=True).strip()
    timed(["make", "setup"], clone)
    setup_s = time.perf_counter() - start
    demo_s = timed(["make", "demo"], clone)
    record = {
        "name": "fresh_clone",
        "commit": commit,
        "machine": f"{cpu_name()}, {os.cpu_count()} cores",
        "date": datetime.now(UTC).strftime("%Y-%m-%d"),
        "load_before": load,
        "setup_s": setup_s,
        "demo_s": demo_s,
        "total_s": setup_s + demo_s,
    }
    record["markdown"] = markdown(record)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(args.out)
    print(record["markdown"])


if __name__ == "__main__":
    main()
