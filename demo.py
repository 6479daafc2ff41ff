"""The main job on the embedded synthetic world (what `make demo` runs).

    python demo.py [--root artifacts] [--seeds 4] [--decoder xy|path]

Generates the demo world, preprocesses it, trains the members of 4x_mixed
and the constant-velocity floor, then one MC-dropout variant per family beside
the member report, Table I and the proposal sweep, and last Table II. Every step
is one of the project's own commands and reuses what is already complete, so a
rerun takes about a minute.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from common.markdown import table

FAMILIES = "lapred,laformer,pgp"


def run(title: str, *args: str) -> float:
    return run_parallel(title, [list(args)])


def run_parallel(title: str, commands: list[list[str]], shown: list[str] | None = None) -> float:
    """Run commands side by side (one torch thread each) and wait for all of them; ``shown``:
    the lines that stand for them in the log (default: the commands themselves)."""
    print(f"\n=== {title} ===", flush=True)
    for line in shown or [f"python {' '.join(args)}" for args in commands]:
        print(f"$ {line}", flush=True)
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


def summary(root: Path, timings: dict[str, float], total: float) -> None:
    print("\n=== Summary ===")
    for title, seconds in timings.items():
        print(f"  {seconds:7.1f} s  {title}")
    print(f"  {total:7.1f} s  total (wall; the side-by-side steps overlap)")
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


def up_to_date(result: Path, root: Path, variant: str) -> bool:
    """A result newer than the proposals of every member of ``variant`` (* = any) it reads:
    a rerun can reuse it."""
    done = result / "results.json"
    if not done.exists():
        return False
    files = root.glob(f"members/*/{variant}/*/proposals/*.npz")
    return done.stat().st_mtime > max((p.stat().st_mtime for p in files), default=0)


def evaluate(
    timings: dict,
    key: str,
    title: str,
    result: Path,
    root: Path,
    *overrides: str,
    variant: str = "deterministic",
) -> None:
    if up_to_date(result, root, variant):
        print(f"\n=== {title} ===\n{result} is newer than every member's proposals: reused")
        return
    timings[key] = run(title, "evaluate.py", *overrides, "force=true", f"paths.root={root}")


def member_overrides(root: Path, decoder: str, model: str, seed: int, variant: str) -> list[str]:
    """train.py overrides of one member (TRAIN_SETTINGS: how the demo trains)."""
    overrides = [f"model={model}", f"seed={seed}", f"variant={variant}", f"paths.root={root}"]
    if model != "cv":
        overrides.append(f"model.decoder={decoder}")
    return [*overrides, *TRAIN_SETTINGS]


# configs/trainer/demo.yaml: validation once, after the last epoch (what it is and why it is
# honest: that file). No loader workers: the two lanes already fill both cores, and a lane's
# process builds each sample once and reuses it for every epoch and every member it trains
# (data.dataset), which a worker process would not share.
TRAIN_SETTINGS = ["trainer=demo", "data.num_workers=0"]


def member_lanes(root: Path, seeds: int, decoder: str) -> list[list[list[str]]]:
    """The cv floor and the members of 4x_mixed (every family x seed), as two lanes of about
    equal work (lists of train.py overrides)."""
    lanes: list[list[list[str]]] = [[], [member_overrides(root, decoder, "cv", 0, "deterministic")]]
    for seed in range(seeds):
        for model in FAMILIES.split(","):
            lanes[seed % 2].append(member_overrides(root, decoder, model, seed, "deterministic"))
    return lanes


def dropout_lanes(root: Path, decoder: str) -> list[list[list[str]]]:
    """One MC-dropout variant per family, as two lanes of about equal work: LAformer's and
    LaPred's in the background, PGP's after the reports and Tables in the other (see main).
    Measured on a 2-core machine (78f3edd): LAformer's 248 s + LaPred's 64 s there, the
    reports, Table I and Fig. 2 (102 s) + PGP's 201 s here."""
    pgp, laformer, lapred = (
        member_overrides(root, decoder, model, 0, "dropout")
        for model in ("pgp", "laformer", "lapred")
    )
    return [[laformer, lapred], [pgp]]


def start_lane(lane: list[list[str]]) -> subprocess.Popen:
    for overrides in lane:
        print(f"$ python train.py {' '.join(overrides)}  (in the background)", flush=True)
    return subprocess.Popen([sys.executable, __file__, "--train-lane", json.dumps(lane)])


def run_lanes(title: str, lanes: list[list[list[str]]]) -> float:
    """Train each lane's members one after another in one process (python demo.py
    --train-lane ...: imports and built samples are paid once per lane), the lanes side
    by side with one torch thread each (two threads in one process thrash on a shared
    2-core machine)."""
    shown = [f"python train.py {' '.join(overrides)}" for lane in lanes for overrides in lane]
    commands = [[__file__, "--train-lane", json.dumps(lane)] for lane in lanes if lane]
    return run_parallel(title, commands, shown)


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
    started = time.perf_counter()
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
    timings["preprocess"] = run(
        "Preprocess train, train_val, val", "-m", "data.preprocess", *common
    )
    timings["train members"] = run_lanes(
        f"Train the cv floor and the 4x_mixed members (decoder={args.decoder})",
        member_lanes(root, args.seeds, args.decoder),
    )
    if args.members_only:
        report(timings, root)
        finish(root, timings, started)
        return
    # The MC-dropout variants only Table II reads: LAformer's and LaPred's train in the
    # background while this process reports and evaluates what needs only the deterministic
    # members, then trains PGP's (two cores, both busy).
    background, foreground = dropout_lanes(root, args.decoder)
    print("\n=== MC-dropout variants, beside the reports, Table I and Fig. 2 ===", flush=True)
    phase = time.perf_counter()
    lane = start_lane(background)
    report(timings, root)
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
        timings,
        "sweep",
        "Fig. 2 (proposal sweep)",
        results / "proposal_sweep",
        root,
        "experiment=proposal_sweep",
        f"experiment.max_members_per_family={args.seeds}",
    )
    timings["train MC-dropout pgp"] = run_lanes("MC-dropout variant of PGP", [foreground])
    if lane.wait() != 0:
        print(f"demo: training the MC-dropout variants failed (exit {lane.returncode}).")
        sys.exit(lane.returncode)
    timings["MC-dropout variants + reports, Table I, Fig. 2 (side by side)"] = (
        time.perf_counter() - phase
    )
    evaluate(
        timings,
        "table2",
        "Table II (compositions)",
        results / "table2",
        root,
        "experiment=table2",
        variant="*",
    )
    finish(root, timings, started)


def report(timings: dict, root: Path) -> None:
    timings["members report"] = run(
        "Members: quality, disagreement and diversity",
        "-m",
        "experiments.member_report",
        "--root",
        str(root),
    )


def markdown(record: dict) -> str:
    """The timings as a table: each step, and the wall time in all."""
    lines = [[name, f"{seconds:.0f} s"] for name, seconds in record["steps_s"].items()]
    lines.append(["demo.py in all (wall, after the install)", f"{record['total_s'] / 60:.1f} min"])
    return table(["step", "time"], lines)


def finish(root: Path, timings: dict, started: float) -> None:
    """The summary, and demo-timings.json: each step, and the total wall time (the steps
    beside the background lane overlap it, so they do not add up to the total)."""
    total = time.perf_counter() - started
    summary(root, timings, total)
    record = {"name": "demo_timings", "steps_s": timings, "total_s": total}
    record["markdown"] = markdown(record)
    path = root / "demo-timings.json"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(path)


if __name__ == "__main__":
    main()
