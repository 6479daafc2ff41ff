"""python -m data.synthetic --out DIR --preset {tiny,demo,full} --seed N [--force] [--oracle-futures F]"""

from __future__ import annotations

import argparse
import sys

from common.entry import one_line_errors
from data.synthetic.presets import PRESETS
from data.synthetic.world import generate_world


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an integer: pass a whole number, e.g. 0"
        ) from None


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        print(f"data.synthetic: error: {message}", file=sys.stderr)
        sys.exit(2)


def summary_lines(s: dict) -> list[str]:
    lines = [
        f"synthetic world: preset {s['preset']}, seed {s['seed']}, generated in {s.get('seconds', 0):.1f} s"
    ]
    for name, m in s["maps"].items():
        ex = m["extent_m"]
        lines.append(
            f"  map {name}: {m['lanes']} lanes + {m['lane_connectors']} connectors, "
            f"{m['intersections']} intersections, {m['stop_lines']} stop lines, "
            f"{m['carparks']} car parks, {ex[0]:.0f} x {ex[1]:.0f} m"
        )
    lines.append("  scenes: " + ", ".join(f"{k} {v}" for k, v in s["scenes"].items()))
    lines.append("  targets: " + ", ".join(f"{k} {v}" for k, v in s["targets"].items()))
    sp = s["target_speed_mps"]
    lines.append(
        f"  target speed (m/s): mean {sp['mean']}, p10 {sp['p10']}, median {sp['p50']}, p90 {sp['p90']}"
    )
    lines.append(f"  oracle futures per train_val/val target: {s['oracle_futures']}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = _Parser(
        prog="python -m data.synthetic", description="Generate a synthetic nuScenes world."
    )
    parser.add_argument(
        "--out", required=True, help="output dataroot (created; must be empty unless --force)"
    )
    parser.add_argument("--preset", default="tiny", help=f"one of {', '.join(PRESETS)}")
    parser.add_argument("--seed", type=_int, default=0)
    parser.add_argument("--force", action="store_true", help="replace an existing output folder")
    parser.add_argument(
        "--oracle-futures", type=_int, default=None, help="oracle futures per target (default 64)"
    )
    args = parser.parse_args(argv)
    try:
        with one_line_errors("data.synthetic"):  # a WorldError is one line and exit 2
            out = generate_world(args.out, args.preset, args.seed, args.force, args.oracle_futures)
    except KeyboardInterrupt:
        print("data.synthetic: error: interrupted; no world was written", file=sys.stderr)
        return 130
    print("\n".join(summary_lines(generate_world.last_summary)))
    print(f"  dataroot: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
