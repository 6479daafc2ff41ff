"""The main job on the embedded synthetic world (what `make demo` runs).

Each step is one of the project's own commands, run in order; every step
reuses what is already complete, so a rerun finishes quickly.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

ROOT = Path("artifacts")
WORLD = ROOT / "worlds" / "demo-seed0"


def run(title: str, *args: str) -> None:
    print(f"\n=== {title} ===", flush=True)
    start = time.perf_counter()
    result = subprocess.run([sys.executable, *args])
    if result.returncode != 0:
        print(f"demo: step '{title}' failed (exit {result.returncode}); see the message above.")
        sys.exit(result.returncode)
    print(f"--- {title}: {time.perf_counter() - start:.1f} s", flush=True)


def main() -> None:
    if not (WORLD / "world.json").exists():
        run("Generate the demo world", "-m", "data.synthetic", "--out", str(WORLD), "--preset", "demo", "--seed", "0")
    run("Devkit baselines on val", "-m", "data.synthetic.baselines", "--dataroot", str(WORLD))


if __name__ == "__main__":
    main()
