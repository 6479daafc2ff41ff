"""The main job on the embedded synthetic world (what `make demo` runs).

    python demo.py [--root artifacts] [--seeds 4] [--decoder xy|path]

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


def member_overrides(root: Path, decoder: str, model: str, seed: int, variant: str) -> list[str]:
    """train.py overrides of one member. No loader workers: the training process builds
    each sample once and reuses it for every epoch and every member it trains
    (data.dataset), which a worker process would not share."""
    overrides = [f"model={model}", f"seed={seed}", f"variant={variant}", f"paths.root={root}"]
    if model != "cv":
        overrides.append(f"model.decoder={decoder}")
    return [*overrides, "data.num_workers=0", *TRAIN_SETTINGS]


# Validation while fitting only picks the best checkpoint: a quarter of train_val does.
TRAIN_SETTINGS = ["++trainer.limit_val_batches=0.25"]


def member_lanes(
    root: Path, seeds: int, decoder: str, dropout: bool = True
) -> list[list[list[str]]]:
    """The cv floor, the members of 4x_mixed (every family x seed) and (``dropout``) one
    MC-dropout variant per family, as two lanes of about equal work (train.py overrides)."""
    lanes: list[list[list[str]]] = [[], [member_overrides(root, decoder, "cv", 0, "deterministic")]]
    for seed in range(seeds):
        for model in FAMILIES.split(","):
            lanes[seed % 2].append(member_overrides(root, decoder, model, seed, "deterministic"))
    for model, lane in (("lapred", 0), ("laformer", 0), ("pgp", 1)) if dropout else ():
        lanes[lane].append(member_overrides(root, decoder, model, 0, "dropout"))
    return lanes


def run_lanes(title: str, lanes: list[list[list[str]]]) -> float:
    """Train each lane's members one after another in one process (python demo.py
    --train-lane ...: imports and built samples are paid once per lane), the lanes side
    by side with one torch thread each (two threads in one process thrash on a shared
    2-core machine)."""
    print(f"\n=== {title} ===", flush=True)
    for lane in lanes:
        for overrides in lane:
            print(f"$ python train.py {' '.join(overrides)}", flush=True)
    start = time.perf_counter()
    processes = [
        subprocess.Popen([sys.executable, __file__, "--train-lane", json.dumps(lane)])
        for lane in lanes
        if lane
    ]
    codes = [process.wait() for process in processes]
    failed = [code for code in codes if code != 0]
    if failed:
        print(f"demo: step '{title}' failed (exit {failed[0]}); see the message above.")
        sys.exit(failed[0])
    seconds = time.perf_counter() - start
    print(f"--- {title}: {seconds:.1f} s", flush=True)
    return seconds


def train_lane(members: list[list[str]]) -> None:
    """What ``train.py <overrides>`` does, for each member of the lane, in this process."""
    from hydra import compose, initialize_config_dir

    from common.entry import one_line_errors
    from train import train_member

    configs = str(Path(__file__).resolve().parent / "configs")
    with one_line_errors("train.py"), initialize_config_dir(configs, version_base="1.3"):
        for overrides in members:
            train_member(compose("train", overrides=overrides))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="artifacts", help="where worlds, members and results go")
    parser.add_argument("--seeds", type=int, default=4, help="deep-ensemble members per family")
    parser.add_argument(
        "--decoder",
        choices=("xy", "path"),
        default="xy",
        help="members' decoder: each family's own (xy) or the lane-path ablation (path; "
        "use its own --root, e.g. artifacts/path)",
    )
    parser.add_argument(
        "--members-only",
        action="store_true",
        help="train the deterministic members and the cv floor, report them, stop (no "
        "MC-dropout variants, no tables): what the path ablation needs",
    )
    parser.add_argument("--train-lane", help=argparse.SUPPRESS)  # internal: see run_lanes
    args = parser.parse_args()
    if args.train_lane:
        train_lane(json.loads(args.train_lane))
        return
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
    timings["world stats"] = run(
        "World statistics (lateral offset of the val ground truth)",
        "-m",
        "data.synthetic.stats",
        "--dataroot",
        str(world),
        "--out",
        str(root / "results" / "world_stats" / "results.json"),
    )
    timings["preprocess"] = run(
        "Preprocess train, train_val, val", "-m", "data.preprocess", *common
    )
    timings["train members"] = run_lanes(
        f"Train the cv floor, the 4x_mixed members and MC-dropout variants (decoder={args.decoder})"
        if not args.members_only
        else f"Train the cv floor and the deterministic members (decoder={args.decoder})",
        member_lanes(root, args.seeds, args.decoder, dropout=not args.members_only),
    )
    timings["members report"] = run(
        "Members: quality, disagreement and diversity",
        "-m",
        "experiments.member_report",
        "--root",
        str(root),
    )
    if args.members_only:
        summary(root, timings)
        (root / "demo-timings.json").write_text(json.dumps(timings, indent=2))
        return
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
