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
    return run_parallel(title, [list(args)])


def run_parallel(title: str, commands: list[list[str]]) -> float:
    """Run commands side by side (one torch thread each) and wait for all of them."""
    print(f"\n=== {title} ===", flush=True)
    for args in commands:
        print(f"$ python {' '.join(args)}", flush=True)
    start = time.perf_counter()
    processes = [subprocess.Popen([sys.executable, *args]) for args in commands]
    codes = [process.wait() for process in processes]
    failed = [code for code in codes if code != 0]
    if failed:
        print(f"demo: step '{title}' failed (exit {failed[0]}); see the message above.")
        sys.exit(failed[0])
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


def up_to_date(result: Path, root: Path) -> bool:
    """A result newer than every member's proposals: a rerun can reuse it."""
    done = result / "results.json"
    if not done.exists():
        return False
    newest = max((p.stat().st_mtime for p in root.glob("members/*/*/*/proposals/*.npz")), default=0)
    return done.stat().st_mtime > newest


def evaluate(
    timings: dict, key: str, title: str, result: Path, root: Path, *overrides: str
) -> None:
    if up_to_date(result, root):
        print(f"\n=== {title} ===\n{result} is newer than every member's proposals: reused")
        return
    timings[key] = run(title, "evaluate.py", *overrides, "force=true", f"paths.root={root}")


def train_sweep(root: Path, tag: str, *overrides: str) -> list[str]:
    """One `train.py -m` multirun with its own Hydra sweep folder and one loader worker."""
    return [
        "train.py",
        "-m",
        *overrides,
        f"paths.root={root}",
        "data.num_workers=1",
        f"hydra.sweep.dir={root}/hydra/demo-{tag}",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="artifacts", help="where worlds, members and results go")
    parser.add_argument("--seeds", type=int, default=4, help="deep-ensemble members per family")
    args = parser.parse_args()
    root = Path(args.root)
    world = root / "worlds" / "demo-seed0"
    common = [f"paths.root={root}"]
    timings: dict[str, float] = {}

    if not (world / "world.json").exists():
        timings["world"] = run(
            "Generate the demo world",
            "-m",
            "data.synthetic",
            "--out",
            str(world),
            "--preset",
            "demo",
            "--seed",
            "0",
        )
    timings["baselines"] = run(
        "Devkit baselines on val", "-m", "data.synthetic.baselines", "--dataroot", str(world)
    )
    timings["preprocess"] = run(
        "Preprocess train, train_val, val", "-m", "data.preprocess", *common
    )
    timings["train cv"] = run("Constant-velocity floor", "train.py", "model=cv", "seed=0", *common)
    # Two training processes side by side: one torch thread each uses both cores without
    # the thrashing that two threads in one process suffer on a shared machine.
    halves = [",".join(str(s) for s in range(args.seeds)[i::2]) for i in range(2)]
    timings["train members"] = run_parallel(
        "Train 4x_mixed members",
        [
            train_sweep(root, f"members{i}", f"model={FAMILIES}", f"seed={half}")
            for i, half in enumerate(halves)
            if half
        ],
    )
    timings["train dropout"] = run_parallel(
        "Train MC-dropout variants",
        [
            train_sweep(root, "dropout0", "model=lapred,laformer", "variant=dropout", "seed=0"),
            train_sweep(root, "dropout1", "model=pgp", "variant=dropout", "seed=0"),
        ],
    )
    timings["members report"] = run(
        "Members: quality and disagreement", "-m", "experiments.member_report", "--root", str(root)
    )
    results = root / "results"
    evaluate(
        timings,
        "table1",
        "Table I (4x_mixed)",
        results / "table1-4x_mixed",
        root,
        "ensemble=4x_mixed",
    )
    evaluate(
        timings, "table2", "Table II (compositions)", results / "table2", root, "experiment=table2"
    )
    evaluate(
        timings,
        "sweep",
        "Fig. 2 (proposal sweep)",
        results / "proposal_sweep",
        root,
        "experiment=proposal_sweep",
        f"experiment.max_members_per_family={args.seeds}",
    )
    summary(root, timings)
    (root / "demo-timings.json").write_text(json.dumps(timings, indent=2))


if __name__ == "__main__":
    main()
