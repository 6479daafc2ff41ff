"""World statistics: multi-modality of oracle futures (do the endpoints form separate
groups?) and how far the ground truth wanders from the lane centre lines.

    python -m data.synthetic.stats --dataroot DIR [--split val]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from common.entry import one_line_errors
from data.synthetic.traffic import WANDER_STD


def endpoint_groups(endpoints: np.ndarray, gap: float = 5.0, min_size: int = 1) -> int:
    """Number of groups of endpoints [F, 2] under single linkage at `gap` metres (two
    endpoints share a group when a chain of endpoints less than `gap` apart joins them),
    counting only groups of at least `min_size` endpoints."""
    n = len(endpoints)
    d = np.linalg.norm(endpoints[:, None] - endpoints[None], axis=-1)
    label = np.arange(n)
    linked = d < gap
    while True:  # propagate the smallest label through the links until stable
        new = np.where(linked, label[None, :], n).min(1)
        if np.array_equal(new, label):
            _, sizes = np.unique(label, return_counts=True)
            return int((sizes >= min_size).sum())
        label = new


def multimodal_share(futures: np.ndarray, gap: float = 5.0, min_fraction: float = 0.0) -> float:
    """Share of targets (futures [A, F, T, 2]) whose endpoints form >= 2 groups, each
    holding at least `min_fraction` of the futures (0: any group, even one future)."""
    if len(futures) == 0:
        return 0.0
    min_size = max(1, int(np.ceil(min_fraction * futures.shape[1])))
    return float(np.mean([endpoint_groups(f[:, -1], gap, min_size) >= 2 for f in futures]))


def lateral_offsets(dataroot: str | Path, split: str = "val", resolution: float = 0.1):
    """|offset| [A * T] of every ground-truth future point of `split` from the nearest lane
    or lane-connector centre line, measured through the devkit (PredictHelper for the
    futures, NuScenesMap.discretize_lanes for the centre lines at `resolution` metres)."""
    from nuscenes import NuScenes
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.prediction import PredictHelper
    from scipy.spatial import cKDTree

    from data.synthetic.devkit_baselines import split_tokens
    from data.synthetic.world import VERSION

    root = Path(dataroot)
    tokens = split_tokens(root, split)
    helper = PredictHelper(NuScenes(VERSION, dataroot=str(root), verbose=False))
    points: dict[str, list[np.ndarray]] = {}
    for token in tokens:
        instance, sample = token.split("_")
        future = helper.get_future_for_agent(instance, sample, 6.0, in_agent_frame=False)
        points.setdefault(helper.get_map_name_from_sample_token(sample), []).append(future)
    out = []
    for map_name, futures in sorted(points.items()):
        nmap = NuScenesMap(str(root), map_name)
        lanes = [r["token"] for r in nmap.lane + nmap.lane_connector]
        centre = np.concatenate(
            [np.asarray(p)[:, :2] for p in nmap.discretize_lanes(lanes, resolution).values()]
        )
        distance, _ = cKDTree(centre).query(np.concatenate(futures))
        out.append(distance)
    return np.concatenate(out)


def markdown(report: dict) -> str:
    """The report's finding: is the median offset inside the range the world is built for?"""
    low, high = report["built_for_m"]
    inside = "inside" if low <= report["lateral_offset_median"] <= high else "outside"
    return (
        f"On the demo world's {report['split']} ground truth ({report['points']} points) the "
        f"median distance from the nearest lane centre is {report['lateral_offset_median']:.3f} "
        f"m (p90 {report['lateral_offset_p90']:.3f} m), {inside} the {low}-{high} m the world is "
        "built for."
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m data.synthetic.stats",
        description="How far the ground truth wanders from the lane centre lines.",
    )
    parser.add_argument("--dataroot", required=True, help="a synthetic (or real) nuScenes root")
    parser.add_argument("--split", default="val", help="prediction split (default val)")
    parser.add_argument("--out", type=Path, help="also write the numbers to this JSON file")
    args = parser.parse_args(argv)
    with one_line_errors("data.synthetic.stats"):
        offsets = lateral_offsets(args.dataroot, args.split)
    p50, p90 = np.percentile(offsets, [50, 90])
    print(
        f"{args.split}: |lateral offset| of the ground truth from the nearest lane centre "
        f"(devkit map API), {len(offsets)} points: median {p50:.3f} m, p90 {p90:.3f} m, "
        f"max {offsets.max():.3f} m"
    )
    if args.out is not None:
        report = {
            "name": "world_stats",
            "dataroot": str(args.dataroot),
            "split": args.split,
            "points": int(len(offsets)),
            "lateral_offset_median": float(p50),
            "lateral_offset_p90": float(p90),
            "lateral_offset_max": float(offsets.max()),
            "built_for_m": list(WANDER_STD),  # the per-vehicle lateral spread it is made with
        }
        report["markdown"] = markdown(report)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_name(f".{args.out.name}.tmp")
        tmp.write_text(json.dumps(report, indent=2) + "\n")
        tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
