"""evaluate.py wall time for Table I on 4x_mixed (median over repeats), as a user runs it.

    python bench/bench_evaluate.py                        # the demo's members under artifacts/
    python bench/bench_evaluate.py --fabricate 500        # 500 fabricated agents, no training

Each repeat is a fresh ``python evaluate.py`` process (imports included) writing to a
throw-away result name; the members and targets are only read.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _machine() -> str:
    cores = len(__import__("os").sched_getaffinity(0))
    return f"{platform.processor() or platform.machine()}, {cores} cores, {platform.system()}"


def run_benchmark(
    root: str | Path | None = None,
    fabricate_agents: int | None = None,
    repeats: int = 3,
    ensemble: str = "4x_mixed",
    overrides: tuple[str, ...] = (),
) -> dict:
    """Median wall time of ``python evaluate.py ensemble=<ensemble>`` over ``repeats`` runs.

    With ``fabricate_agents`` the members are fabricated (tests/fixtures/ensemble.py) into a temp
    root; otherwise ``root`` (default ``artifacts``) must hold the trained members.
    """
    scratch = None
    if fabricate_agents:
        sys.path.insert(0, str(REPO))
        from tests.fixtures.ensemble import fabricate_world

        scratch = Path(tempfile.mkdtemp(prefix="bench-evaluate-"))
        fabricate_world(scratch, agents=int(fabricate_agents), seeds=4)
        root = scratch
    root = Path(root or REPO / "artifacts").resolve()
    seconds = []
    try:
        for repeat in range(repeats):
            command = [
                sys.executable,
                str(REPO / "evaluate.py"),
                f"paths.root={root}",
                f"ensemble={ensemble}",
                f"name=bench-evaluate-{repeat}",
                "force=true",
                "figure1.enabled=false",
                *overrides,
            ]
            if fabricate_agents:
                command.append("offroad=false")  # fabricated targets have no map
            started = time.perf_counter()
            done = subprocess.run(command, cwd=REPO, capture_output=True, text=True)
            seconds.append(time.perf_counter() - started)
            if done.returncode != 0:
                raise RuntimeError(f"evaluate.py failed: {done.stderr.strip().splitlines()[-1:]}")
            shutil.rmtree(root / "results" / f"bench-evaluate-{repeat}", ignore_errors=True)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {
        "name": f"evaluate.py table1 {ensemble}",
        "members": "fabricated" if fabricate_agents else str(root),
        "agents": fabricate_agents,
        "repeats": repeats,
        "seconds_median": statistics.median(seconds),
        "seconds": seconds,
        "peak_rss_mib": peak_kib / 1024,
        "machine": _machine(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--root", default=None, help="paths.root holding members (default artifacts)"
    )
    parser.add_argument("--fabricate", type=int, default=None, help="fabricate N agents instead")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ensemble", default="4x_mixed")
    parser.add_argument("overrides", nargs="*", help="extra evaluate.py overrides")
    args = parser.parse_args()
    result = run_benchmark(
        args.root, args.fabricate, args.repeats, args.ensemble, tuple(args.overrides)
    )
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
