"""The main job on the embedded synthetic world (what `make demo` runs).

    python demo.py [--root artifacts] [--seeds 4]

Generates the demo world, preprocesses it, trains the members of 4x_mixed
plus one MC-dropout variant per family and the constant-velocity floor,
then evaluates Table I, Table II and the proposal sweep. Every step is one
of the project's own commands and reuses what is already complete, so a
rerun takes about a minute.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

FAMILIES = "lapred,laformer,pgp"


def run(title: str, *args: str) -> float:
    print(f"\n=== {title} ===\n$ python {' '.join(args)}", flush=True)
    start = time.perf_counter()
    result = subprocess.run([sys.executable, *args])
    if result.returncode != 0:
        print(f"demo: step '{title}' failed (exit {result.returncode}); see the message above.")
        sys.exit(result.returncode)
    seconds = time.perf_counter() - start
    print(f"--- {title}: {seconds:.1f} s", flush=True)
    return seconds


def summary(root: Path, timings: dict[str, float]) -> None:
    print("\n=== Summary ===")
    for title, seconds in timings.items():
        print(f"  {seconds:7.1f} s  {title}")
    print(f"  {sum(timings.values()):7.1f} s  total")
    results = root / "results"
    for folder in sorted(p for p in results.iterdir() if p.is_dir()) if results.exists() else []:
        print(f"\n{folder}/")
        for path in sorted(folder.rglob("*")):
            if path.is_file() and path.suffix in {".md", ".csv", ".json", ".png"}:
                print(f"  {path.relative_to(folder)}")
    table = results / "table1-4x_mixed" / "table.md"
    if table.exists():
        print(f"\nTable I ({table}):\n")
        print(table.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="artifacts", help="where worlds, members and results go")
    parser.add_argument("--seeds", type=int, default=4, help="deep-ensemble members per family")
    args = parser.parse_args()
    root = Path(args.root)
    world = root / "worlds" / "demo-seed0"
    common = [f"paths.root={root}"]
    seeds = ",".join(str(s) for s in range(args.seeds))
    timings: dict[str, float] = {}

    if not (world / "world.json").exists():
        timings["world"] = run("Generate the demo world", "-m", "data.synthetic", "--out", str(world), "--preset", "demo", "--seed", "0")
    timings["baselines"] = run("Devkit baselines on val", "-m", "data.synthetic.baselines", "--dataroot", str(world))
    timings["preprocess"] = run("Preprocess train, train_val, val", "-m", "data.preprocess", *common)
    timings["train cv"] = run("Constant-velocity floor", "train.py", "model=cv", "seed=0", *common)
    timings["train members"] = run("Train 4x_mixed members", "train.py", "-m", f"model={FAMILIES}", f"seed={seeds}", *common)
    timings["train dropout"] = run("Train MC-dropout variants", "train.py", "-m", f"model={FAMILIES}", "variant=dropout", "seed=0", *common)
    timings["table1"] = run("Table I (4x_mixed)", "evaluate.py", "ensemble=4x_mixed", "force=true", *common)
    timings["table2"] = run("Table II (compositions)", "evaluate.py", "experiment=table2", "force=true", *common)
    timings["sweep"] = run(
        "Fig. 2 (proposal sweep)", "evaluate.py", "experiment=proposal_sweep", "force=true",
        f"experiment.max_members_per_family={args.seeds}", *common,
    )
    summary(root, timings)
    (root / "demo-timings.json").write_text(json.dumps(timings, indent=2))


if __name__ == "__main__":
    main()
